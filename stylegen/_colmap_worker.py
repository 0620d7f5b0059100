"""COLMAP SIFT extraction, matching and triangulation with known, fixed cameras, as a child process.

``stylegen.sparse`` runs this file with ``python _colmap_worker.py REQUEST.json``; it is the only code in the
project that imports pycolmap, and it imports nothing of the project. The work runs in its own process because
pycolmap 4.1/4.2 (4.2.1 checked) corrupts the process that imports it:

- its extension exports a static zlib; anything loaded after it that deflates (cv2.imwrite of a PNG, Python's
  own ``zlib``/``gzip``) aborts with "free(): invalid pointer" unless the system zlib was loaded first;
- it installs glog's failure-signal handlers (SIGTERM, SIGSEGV, SIGABRT, ...), which print a stack trace and
  can deadlock on a corrupted heap instead of letting the process die.

So the parent process never imports pycolmap, and here Python's ``zlib`` is imported before pycolmap anyway.

Coordinates in the request and the result are COLMAP's: the top-left pixel's centre is (0.5, 0.5), for the
principal points given and the keypoints returned. Poses are world -> camera and stay fixed.

Request (JSON): ``database``, ``image_dir``, ``output_dir``, ``result`` (paths); ``images``: a list of
``{"name", "params": [fx, fy, cx, cy], "rotation": 3x3, "translation": 3}``; ``pairs``: a list of
``[name1, name2]`` to match, or null for exhaustive matching; ``max_image_size``, ``max_num_features``,
``min_angle_deg``, ``ignore_two_view_tracks``, ``num_threads``, ``seed``, ``device`` ("cpu", "auto", "cuda").

Result (.npz, uncompressed): ``xyz`` (P, 3) float64 world, ``error`` (P,) float64 px, ``track_point`` (N,)
int64 row of xyz, ``track_image`` (N,) int64 index into the request's ``images``, ``track_xy`` (N, 2) float64
COLMAP pixels, ``keypoints`` (V,) int64 per request image, ``verified_pairs`` () int64 (image pairs with inlier matches).
"""

from __future__ import annotations

import json
import sys
import zlib  # noqa: F401  (loads the system zlib before pycolmap's; see the module docstring)
from pathlib import Path

import numpy as np
import pycolmap


def _extract(request: dict) -> None:
    """SIFT features for every image, one PINHOLE camera per image (its parameters are set afterwards)."""
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = request["max_image_size"]
    extraction.num_threads = request["num_threads"]
    extraction.sift.max_num_features = request["max_num_features"]
    pycolmap.extract_features(
        request["database"],
        request["image_dir"],
        image_names=[img["name"] for img in request["images"]],
        camera_mode=pycolmap.CameraMode.PER_IMAGE,
        reader_options=reader,
        extraction_options=extraction,
        device=pycolmap.Device.__members__[request["device"]],
    )


def _set_known_cameras(db: pycolmap.Database, request: dict) -> None:
    """Overwrite each image's camera in the database with the known intrinsics (a calibrated prior)."""
    params = {img["name"]: img["params"] for img in request["images"]}
    for image in db.read_all_images():
        camera = db.read_camera(image.camera_id)
        camera.params = params[image.name]
        camera.has_prior_focal_length = True
        db.update_camera(camera)


def _match(request: dict) -> None:
    """Exhaustive matching, or only the listed pairs, with geometric verification (seeded RANSAC)."""
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = request["num_threads"]
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = request["seed"]
    device = pycolmap.Device.__members__[request["device"]]
    if request["pairs"] is None:
        pycolmap.match_exhaustive(
            request["database"], matching_options=matching, verification_options=verification, device=device
        )
        return
    match_list = Path(request["output_dir"]) / "match_list.txt"
    match_list.write_text("".join(f"{a} {b}\n" for a, b in request["pairs"]))
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = str(match_list)
    pycolmap.match_image_pairs(
        request["database"],
        matching_options=matching,
        pairing_options=pairing,
        verification_options=verification,
        device=device,
    )


def _known_pose_reconstruction(db: pycolmap.Database, request: dict) -> pycolmap.Reconstruction:
    """The database's cameras and images (their ids, which follow no fixed order) with the given poses,
    matched by image name."""
    poses = {img["name"]: img for img in request["images"]}
    rec = pycolmap.Reconstruction()
    for camera in db.read_all_cameras():
        rec.add_camera_with_trivial_rig(camera)
    for image in db.read_all_images():
        pose = poses[image.name]
        cam_from_world = pycolmap.Rigid3d(
            pycolmap.Rotation3d(np.asarray(pose["rotation"], dtype=np.float64)),
            np.asarray(pose["translation"], dtype=np.float64),
        )
        rec.add_image_with_trivial_frame(image, cam_from_world)
    return rec


def _triangulate(rec: pycolmap.Reconstruction, request: dict) -> pycolmap.Reconstruction:
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = request["num_threads"]
    options.random_seed = request["seed"]
    options.extract_colors = False
    options.triangulation.min_angle = request["min_angle_deg"]
    options.triangulation.ignore_two_view_tracks = request["ignore_two_view_tracks"]
    options.triangulation.random_seed = request["seed"]
    options.mapper.filter_min_tri_angle = request["min_angle_deg"]
    options.mapper.random_seed = request["seed"]
    output = Path(request["output_dir"]) / "model"
    output.mkdir(parents=True, exist_ok=True)
    return pycolmap.triangulate_points(
        rec,
        request["database"],
        request["image_dir"],
        str(output),
        clear_points=True,
        options=options,
        refine_intrinsics=False,
    )


def _result_arrays(rec: pycolmap.Reconstruction | None, request: dict) -> dict[str, np.ndarray]:
    """Points (ascending COLMAP id) and every track element, images as indices into the request."""
    index_of_name = {img["name"]: i for i, img in enumerate(request["images"])}
    xyz, error, track_point, track_image, track_xy = [], [], [], [], []
    if rec is not None:
        image_index = {image_id: index_of_name[image.name] for image_id, image in rec.images.items()}
        for row, point_id in enumerate(sorted(rec.points3D)):
            point = rec.points3D[point_id]
            xyz.append(point.xyz)
            error.append(point.error)
            for element in point.track.elements:
                track_point.append(row)
                track_image.append(image_index[element.image_id])
                track_xy.append(rec.images[element.image_id].points2D[element.point2D_idx].xy)
    return {
        "xyz": np.asarray(xyz, dtype=np.float64).reshape(-1, 3),
        "error": np.asarray(error, dtype=np.float64),
        "track_point": np.asarray(track_point, dtype=np.int64),
        "track_image": np.asarray(track_image, dtype=np.int64),
        "track_xy": np.asarray(track_xy, dtype=np.float64).reshape(-1, 2),
    }


def run(request: dict) -> None:
    """Extract, match, triangulate; write the result npz. Nothing to triangulate gives empty arrays."""
    pycolmap.logging.minloglevel = 2  # errors only; glog's INFO/WARNING lines are progress chatter
    pycolmap.set_random_seed(request["seed"])
    _extract(request)
    with pycolmap.Database.open(request["database"]) as db:
        _set_known_cameras(db, request)
    _match(request)
    with pycolmap.Database.open(request["database"]) as db:
        names = {image.image_id: image.name for image in db.read_all_images()}
        keypoints = {names[i]: db.num_keypoints_for_image(i) for i in names}
        verified_pairs = sum(len(g.inlier_matches) > 0 for g in db.read_two_view_geometries()[1])
        rec = _known_pose_reconstruction(db, request) if verified_pairs > 0 else None
    if rec is not None:
        rec = _triangulate(rec, request)
    arrays = _result_arrays(rec, request)
    arrays["keypoints"] = np.array([keypoints.get(img["name"], 0) for img in request["images"]], dtype=np.int64)
    arrays["verified_pairs"] = np.array(verified_pairs, dtype=np.int64)
    np.savez(request["result"], **arrays)


if __name__ == "__main__":
    run(json.loads(Path(sys.argv[1]).read_text()))
