"""COLMAP structure from motion from images alone, one step per run, as a child process of ``trainer.prepare``.

``python _sfm_worker.py STEP REQUEST.json``; STEP is ``features`` (SIFT extraction and matching into a
database), ``mapping`` (incremental mapping: the largest model) or ``undistort`` (undistortion to PINHOLE,
the crop to the scene's size, view names, the model and a numeric export). This file and
``stylegen/_colmap_worker.py`` are the only importers of pycolmap, and neither imports anything of the
project: pycolmap 4.1/4.2 corrupts the process that imports it (its static zlib breaks later PNG/gzip
writes unless the system zlib was loaded first; its glog signal handlers can hang a dying process), so it
runs here, with Python's ``zlib`` imported before it. See docs/pycolmap.md.

Coordinates here are COLMAP's (the top-left pixel's centre is (0.5, 0.5)); poses are world -> camera. Every
image is looked up by name (the database's ids follow no fixed order). Progress: one ``registered`` line on
stdout per image registered after the initial pair. The request's keys are the paths and options each step
reads (``trainer.prepare`` builds them). The export (.npz), one row per registered image in source-name
order: ``name`` (written name), ``source``, ``undistorted`` (path), ``params`` (V, 4) PINHOLE fx, fy, cx, cy
after the crop, ``crop`` (V, 2) offsets (x, y), ``cam_from_world`` (V, 3, 4), ``size`` (W, H); ``xyz`` (P, 3)
points; ``track_point``, ``track_image`` (N,) one row per observation (a view may observe a point twice).
"""

from __future__ import annotations

import json
import sys
import zlib  # noqa: F401  (loads the system zlib before pycolmap's; see the module docstring)
from pathlib import Path

import numpy as np
import pycolmap


def features(request: dict) -> None:
    """SIFT on every image (one camera per image size, SIMPLE_RADIAL) and exhaustive or sequential matching."""
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = request["max_image_size"]
    extraction.num_threads = request["num_threads"]
    extraction.sift.max_num_features = request["max_num_features"]
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "SIMPLE_RADIAL"
    pycolmap.extract_features(
        request["database"],
        request["image_dir"],
        image_names=request["images"],
        camera_mode=pycolmap.CameraMode.AUTO,
        reader_options=reader,
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = request["num_threads"]
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = request["seed"]
    if request["matcher"] == "sequential":
        pairing = pycolmap.SequentialPairingOptions()
        pycolmap.match_sequential(
            request["database"],
            matching_options=matching,
            pairing_options=pairing,
            verification_options=verification,
            device=pycolmap.Device.cpu,
        )
    else:
        pycolmap.match_exhaustive(
            request["database"],
            matching_options=matching,
            verification_options=verification,
            device=pycolmap.Device.cpu,
        )


def mapping(request: dict) -> None:
    """Incremental mapping; the model with the most registered images is written to ``model_dir``."""
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = request["num_threads"]
    options.random_seed = request["seed"]
    options.mapper.random_seed = request["seed"]
    options.triangulation.random_seed = request["seed"]

    def registered() -> None:
        print("registered", flush=True)

    scratch = Path(request["scratch_dir"])
    scratch.mkdir(parents=True, exist_ok=True)
    models = pycolmap.incremental_mapping(
        request["database"], request["image_dir"], str(scratch), options=options, next_image_callback=registered
    )
    model_dir = Path(request["model_dir"])
    model_dir.mkdir(parents=True, exist_ok=True)
    if not models:
        return
    best = max(models.values(), key=lambda rec: rec.num_reg_images())
    best.write_binary(str(model_dir))


def undistort(request: dict) -> None:
    """Undistort the model to PINHOLE (longest side at most ``max_size``), crop every image about its centre
    to the largest size, multiple of ``multiple`` in both dims, that every undistorted image covers; name the
    images ``{index:08d}.jpg`` (JPEG sources) or ``.png`` in the order of their source names; write the model
    (cropped, renamed) to ``sparse_dir`` and the numeric export to ``export`` (.npz)."""
    work = Path(request["undistort_dir"])
    options = pycolmap.UndistortCameraOptions()
    options.max_image_size = request["max_size"]
    pycolmap.undistort_images(
        str(work), request["model_dir"], request["image_dir"], undistort_options=options,
        num_threads=request["num_threads"],
    )  # fmt: skip
    rec = pycolmap.Reconstruction(str(work / "sparse"))
    multiple = request["multiple"]
    width = min(camera.width for camera in rec.cameras.values()) // multiple * multiple
    height = min(camera.height for camera in rec.cameras.values()) // multiple * multiple
    if width == 0 or height == 0:
        raise SystemExit(f"undistorted images smaller than {multiple} px; raise --max-size")
    crops = {}
    for camera_id, camera in rec.cameras.items():
        ox, oy = (camera.width - width) // 2, (camera.height - height) // 2
        fx, fy, cx, cy = camera.params
        camera.width, camera.height = width, height
        camera.params = [fx, fy, cx - ox, cy - oy]
        crops[camera_id] = (ox, oy)
    order = sorted(rec.images, key=lambda i: rec.images[i].name)
    index_of = {image_id: row for row, image_id in enumerate(order)}
    export: dict[str, list] = {"name": [], "source": [], "params": [], "crop": [], "cam_from_world": []}
    for image_id in order:
        image = rec.images[image_id]
        ox, oy = crops[image.camera_id]
        for point2d in image.points2D:
            point2d.xy = point2d.xy - np.array([ox, oy], dtype=np.float64)
        suffix = ".jpg" if Path(image.name).suffix.lower() in (".jpg", ".jpeg") else ".png"
        export["source"].append(image.name)
        export["name"].append(f"{index_of[image_id]:08d}{suffix}")
        export["params"].append(list(rec.cameras[image.camera_id].params))
        export["crop"].append([ox, oy])
        export["cam_from_world"].append(image.cam_from_world().matrix())
    track_point, track_image, xyz = [], [], []
    for row, point_id in enumerate(sorted(rec.points3D)):
        point = rec.points3D[point_id]
        xyz.append(point.xyz)
        for element in point.track.elements:
            track_point.append(row)
            track_image.append(index_of[element.image_id])
    for image_id in order:
        rec.images[image_id].name = export["name"][index_of[image_id]]
    sparse = Path(request["sparse_dir"])
    sparse.mkdir(parents=True, exist_ok=True)
    rec.write_binary(str(sparse))
    np.savez(
        request["export"],
        name=np.array(export["name"]),
        source=np.array(export["source"]),
        undistorted=np.array([str(work / "images" / s) for s in export["source"]]),
        params=np.asarray(export["params"], dtype=np.float64).reshape(-1, 4),
        size=np.array([width, height], dtype=np.int64),
        crop=np.asarray(export["crop"], dtype=np.int64).reshape(-1, 2),
        cam_from_world=np.asarray(export["cam_from_world"], dtype=np.float64).reshape(-1, 3, 4),
        xyz=np.asarray(xyz, dtype=np.float64).reshape(-1, 3),
        track_point=np.asarray(track_point, dtype=np.int64),
        track_image=np.asarray(track_image, dtype=np.int64),
    )


STEPS = {"features": features, "mapping": mapping, "undistort": undistort}

if __name__ == "__main__":
    pycolmap.logging.minloglevel = 2  # errors only; glog's INFO/WARNING lines are progress chatter
    step, request_path = sys.argv[1], Path(sys.argv[2])
    request = json.loads(request_path.read_text())
    pycolmap.set_random_seed(request["seed"])
    STEPS[step](request)
