"""Synthetic DTU-like multi-view scenes with exact ground truth: ``python -m common.sources.synth --out DIR``.

This docstring is the dataset's specification; the modules hold one step each, in pipeline order:
:mod:`.config` (the fixed world and what a dataset varies: SynthConfig, profiles), :mod:`.domains` (how
scenes are imaged), :mod:`.rig` (the cameras and the depth range), :mod:`.primitives` (ray-surface
intersection), :mod:`.textures` and :mod:`.scene` (drawing a scene from the seed), :mod:`.raycast` (rays,
exact depth, back-projection), :mod:`.render` (shading and tone), :mod:`.gt` (the GT cloud and observation
mask), :mod:`.pairs` (view selection), :mod:`.writers` (the two on-disk layouts), :mod:`.generate` (the
whole dataset, reruns) and :mod:`.cli`.

The embedded default dataset for demos and tests: every stage of the project runs on it with nothing
downloaded. Each scene is a textured ground plane and backdrop with 3-6 textured boxes, spheres and
cylinders on it, seen by one camera rig (shared by all scenes, as in DTU) under several lights.

Geometry and conventions
- World units are mm, z up; the ground is z = 0, the backdrop the plane y = BACKDROP_Y facing the cameras.
  Both are finite rectangles: rays that miss every surface have depth 0 (invalid) and a dark background.
- Cameras sit on a spherical cap of radius CAP_RADIUS around LOOK_AT, in rows of equal elevation ordered
  serpentine (consecutive ids are neighbours), image up = world up. Extrinsics are world -> camera;
  K has fx = fy = 1.8 * W and the principal point (W/2, H/2); pixel centres sit at integer coordinates
  (pixel (row i, column j) is u = j, v = i). Camera matrices are rounded to what cam.txt stores, so the
  files describe exactly the cameras that rendered the images.
- Depth is the camera-frame z of the first surface hit by the ray through the pixel centre, by analytic
  ray casting in float64 (vectorised numpy, no per-pixel Python), then stored as float32. Colour is
  rendered at 2x2 samples per pixel (offsets +-0.25 px) and area-averaged, so edges are anti-aliased
  while depth stays exact at pixel centres.
- Shading: Lambertian albedo * (ambient + strength * max(0, n . l)) per light, plus the domain's fill
  lights (none in ``mixed``), white balance and exposure, then gamma, contrast, Gaussian blur and Gaussian
  sensor noise (no shadows).
- Scenes differ in visual style on purpose (the distribution gap SDA-MVS is about): texture family
  (:mod:`common.sources.synth.textures`), palette, white balance, lights, contrast, noise, blur. All drawn from the seed
  and recorded in ``synth.json``. Every random choice comes from ``numpy.random.default_rng([seed, ...])``;
  the same config gives byte-identical files.
- Domains (``--domain``, :mod:`common.sources.synth.domains`, its docstring has the table): the ranges those looks are
  drawn from. ``mixed`` (the default) gives every scene its own; ``studio``, ``dusk`` and ``overcast`` image
  every scene alike. The domain changes images and GT point colours only: depth maps, masks, cams,
  pair.txt, lists, GT point positions and obs_mask.npz are byte-identical across domains for one seed.

Layout ``generic`` (per-scene, the colmap2mvsnet-like layout)::

    DIR/synth.json                         config, version, rig, per-scene style and objects, a named
                                           domain's parameters (written last; no domain entry: mixed)
    DIR/lists/{train,val,test}.txt         scene names
    DIR/SCENE/pair.txt                     10 best sources per view (the rig's pair: same in every scene)
    DIR/SCENE/cams/{id:08d}_cam.txt        K at the image size, "DEPTH_MIN DEPTH_INTERVAL 192 DEPTH_MAX"
    DIR/SCENE/images/{id:08d}_{light}.png  8-bit RGB
    DIR/SCENE/depths/{id:08d}.pfm          GT depth at pixel centres, 0 where invalid
    DIR/SCENE/masks/{id:08d}.png           255 where depth > 0, else 0
    DIR/SCENE/gt/points.ply                GT cloud on the visible surfaces (binary, with colour)
    DIR/SCENE/gt/obs_mask.npz              evaluation bounds (see below)

Layout ``dtu`` (the DTU training layout as MVSNet/CasMVSNet distribute it)::

    DIR/synth.json, DIR/lists/{train,val,test}.txt      ("scan{N}" names, N = 1, 2, ...)
    DIR/Cameras/pair.txt
    DIR/Cameras/train/{vid:08d}_cam.txt                 K for (W/4)x(H/4), depth line "DEPTH_MIN DEPTH_INTERVAL"
    DIR/Rectified/scan{N}_train/rect_{vid+1:03d}_{light}_r5000.png
    DIR/Depths/scan{N}_train/depth_map_{vid:04d}.pfm    (W/4)x(H/4): cv2 INTER_NEAREST resize of the WxH depth
    DIR/Depths/scan{N}_train/depth_visual_{vid:04d}.png
    DIR/Depths_raw/scan{N}/depth_map_{vid:04d}.pfm      2(W+160) x 2(H+88), K_raw = 2 * (K shifted by +80, +44)
    DIR/Depths_raw/scan{N}/depth_visual_{vid:04d}.png
    DIR/scan{N}_gt/points.ply, obs_mask.npz             GT as in the generic layout

``raw[::2, ::2][44:44+H, 80:80+W]`` (CasMVSNet's nearest halving and centre crop) is bit for bit the
generic depth map: the raw map is cast on its own grid and then the generic map is written into it.
Both layouts of one config hold the same data (images, cameras, depth range, pairs, GT).

Depth range (one for the rig, as in DTU): DEPTH_MIN = floor(d_min - margin), DEPTH_INTERVAL =
(d_max + margin - DEPTH_MIN) / (191 * 1.06) rounded up to 0.01 mm, DEPTH_MAX = DEPTH_MIN + 191 * 1.06 *
DEPTH_INTERVAL, with d_min, d_max over all visible depths of all views and scenes and margin 5% of
their span (the CasMVSNet recipe reads 192 hypotheses with interval_scale 1.06).

Pairs: score(i, j) = G(angle between the two cameras seen from LOOK_AT) * (mean over scenes of the
share of view i's valid pixels whose point is visible in view j: projects inside j where j's depth agrees
within 1%); G is colmap2mvsnet's Gaussian (peak at 5 degrees, sigma 1 below, 10 above). Top 10 (or V-1).

obs_mask.npz: ``origin`` (3,) mm, ``voxel_size`` () mm, ``mask`` (X, Y, Z) bool, ``plane`` (4,).
Voxel (i, j, k) covers ``origin + [i, i+1) * voxel_size`` (and likewise in y, z): index =
floor((p - origin) / voxel_size). ``mask`` marks voxels holding valid depth points of at least 2 views,
dilated by one voxel (analogous to DTU's ObsMask). ``plane`` = (0, 0, 1, -GROUND_MARGIN): a*x+b*y+c*z+d > 0
above the ground (DTU's Plane: completeness counts GT points above it). points.ply: the union of every
view's colour-sample hits (exact surface points, 2x the image resolution), thinned to one point per cube of
``gt_spacing`` mm; colour = the surface's albedo (the texture, unlit). Sizes follow the pixel footprint f at
CAP_RADIUS (0.56 mm at 640x512, 2.26 mm at 160x128): voxel_size = ceil(2 f) mm, gt_spacing = max(0.5, f/2) mm.

Reruns: ``synth.json`` is written last; the same config again is a no-op, another config (another domain
included) is refused (:class:`DataError`), a folder without ``synth.json`` (an interrupted run) is written over.
"""
