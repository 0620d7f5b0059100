"""Multi-view geometry in torch: projection, back-projection, plane-sweep homography warping, and
warping a source image into the reference view by a depth map.

Conventions (the CasMVSNet ones, fixed here for every caller)
- Extrinsics E are world -> camera (4, 4); intrinsics K (3, 3); a "projection" is the 4x4
  ``P = [K 0; 0 1] @ E`` mapping world points to (u*z, v*z, z, 1).
- Pixel centres sit at integer coordinates: pixel (row i, column j) is the point u = j, v = i.
- Sampling uses ``grid_sample(..., align_corners=True)`` with the normalisation ``u / ((W - 1) / 2) - 1``,
  which maps the pixel centres u = 0 and u = W-1 to -1 and +1. The official CasMVSNet code wrote this
  normalisation and ran under PyTorch 1.2, whose grid_sample default was align_corners=True; its released
  weights were trained that way, so it is fixed here, not left to the default.
- Depths are in scene units (mm on DTU); a point in front of a camera has z > 0.
- Precision: the matrix products run in the inputs' dtype also under ``torch.autocast`` (which would take
  them to bf16 / fp16: pixel coordinates near 1000 then land several pixels off); see :func:`full_precision`.
"""

from __future__ import annotations

import contextlib

import torch
import torch.nn.functional as F

BORDER_TOLERANCE_PX = 1e-2  # px; float32 round-off of an identity warp at DTU 1600x1200 measured 7e-4 px


def full_precision(tensor: torch.Tensor) -> contextlib.AbstractContextManager:
    """Autocast off on ``tensor``'s device, for geometry: inside, products keep their inputs' dtype."""
    return torch.autocast(tensor.device.type, enabled=False)


def pixel_grid(height: int, width: int, device: torch.device | None = None, dtype=torch.float32) -> torch.Tensor:
    """Homogeneous pixel centres (3, H*W): rows u (column index), v (row index), 1; row-major order."""
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype),
        torch.arange(width, device=device, dtype=dtype),
        indexing="ij",
    )
    return torch.stack((u.reshape(-1), v.reshape(-1), torch.ones_like(u).reshape(-1)))


def normalize_pixels(uv: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Pixel coordinates (..., 2) as (u, v) -> grid_sample coordinates for align_corners=True."""
    return torch.stack((uv[..., 0] / ((width - 1) / 2) - 1, uv[..., 1] / ((height - 1) / 2) - 1), dim=-1)


def intrinsic_projection(intrinsic: torch.Tensor, extrinsic: torch.Tensor) -> torch.Tensor:
    """``[K 0; 0 1] @ E`` for batched K (B, 3, 3) and E (B, 4, 4), computed as CasMVSNet does
    (the top 3x4 block replaced by ``K @ E[:3, :4]``)."""
    proj = extrinsic.clone()
    with full_precision(extrinsic):
        proj[:, :3, :4] = torch.matmul(intrinsic, extrinsic[:, :3, :4])
    return proj


def backproject(depth: torch.Tensor, intrinsic: torch.Tensor, extrinsic: torch.Tensor) -> torch.Tensor:
    """Lift every pixel of a depth map to world coordinates.

    depth (B, H, W) in scene units; intrinsic (B, 3, 3); extrinsic (B, 4, 4) world -> camera.
    Returns (B, 3, H, W) world points.
    """
    b, h, w = depth.shape
    rays = torch.matmul(torch.linalg.inv(intrinsic), pixel_grid(h, w, depth.device, depth.dtype))
    cam = rays * depth.reshape(b, 1, h * w)  # (B, 3, HW) camera frame
    rot, trans = extrinsic[:, :3, :3], extrinsic[:, :3, 3:4]
    world = torch.linalg.solve(rot, cam - trans)  # exact inverse of project, R need not be orthonormal
    return world.reshape(b, 3, h, w)


def project(
    points: torch.Tensor, intrinsic: torch.Tensor, extrinsic: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project world points (B, 3, N) into a camera. Returns pixels (B, 2, N) as (u, v) and depth z (B, N).

    Points at z <= 0 get non-finite or meaningless pixels; callers mask them with ``z > 0``.
    """
    cam = torch.matmul(extrinsic[:, :3, :3], points) + extrinsic[:, :3, 3:4]
    pix = torch.matmul(intrinsic, cam)
    z = pix[:, 2]
    return pix[:, :2] / z.unsqueeze(1), z


def sampling_layout(feature: torch.Tensor) -> torch.Tensor:
    """``feature`` (B, C, H, W) in the memory layout grid_sample reads fastest on its device: channels_last
    on the CPU (a no-op when it already is), where PyTorch's kernel then reads the C values of each bilinear
    tap side by side instead of H*W apart. The same values and gradients bit for bit (the output is
    contiguous either way); the speed-up is measured by `make bench-predict` (docs/performance.md). Unchanged
    on other devices, where the channel-planar layout keeps
    neighbouring threads' reads together."""
    return feature.contiguous(memory_format=torch.channels_last) if feature.device.type == "cpu" else feature


def homography_warp(
    src_feature: torch.Tensor, src_proj: torch.Tensor, ref_proj: torch.Tensor, depth_values: torch.Tensor
) -> torch.Tensor:
    """Plane-sweep warping of a source feature map into the reference view for a set of depth hypotheses.

    src_feature (B, C, H, W); src_proj, ref_proj (B, 4, 4) projections (see module doc) at the feature
    map's resolution; depth_values (B, D) fronto-parallel planes or (B, D, H, W) per-pixel hypotheses.
    Returns (B, C, D, H, W): the source feature seen at each reference pixel and depth, bilinear, zero
    outside the source image. Points behind the source camera are not masked (as in CasMVSNet).
    Differentiable in ``src_feature``; the sampling grid carries no gradient (as in CasMVSNet). The
    arithmetic follows CasMVSNet's operation order so its weights reproduce; the pixel grid takes the
    projections' dtype (float32 as in CasMVSNet, float64 for checks).
    """
    b, c, h, w = src_feature.shape
    d = depth_values.shape[1]
    with torch.no_grad(), full_precision(src_feature):
        proj = torch.matmul(src_proj, torch.inverse(ref_proj))
        rot, trans = proj[:, :3, :3], proj[:, :3, 3:4]
        xyz = pixel_grid(h, w, src_feature.device, proj.dtype).unsqueeze(0).expand(b, 3, h * w)
        rot_xyz = torch.matmul(rot, xyz)  # (B, 3, HW)
        rot_depth_xyz = rot_xyz.unsqueeze(2) * depth_values.reshape(b, 1, d, -1)  # (B, 3, D, HW)
        proj_xyz = rot_depth_xyz + trans.reshape(b, 3, 1, 1)
        proj_xy = proj_xyz[:, :2] / proj_xyz[:, 2:3]  # (B, 2, D, HW)
        grid = normalize_pixels(proj_xy.permute(0, 2, 3, 1), h, w).to(src_feature.dtype)  # (B, D, HW, 2)
    warped = F.grid_sample(
        sampling_layout(src_feature),
        grid.reshape(b, d * h, w, 2),
        mode="bilinear",
        padding_mode="zeros",
        align_corners=True,
    )
    return warped.reshape(b, c, d, h, w)


def warp_by_depth(
    src_image: torch.Tensor,
    ref_depth: torch.Tensor,
    ref_intrinsic: torch.Tensor,
    ref_extrinsic: torch.Tensor,
    src_intrinsic: torch.Tensor,
    src_extrinsic: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp a source image into the reference view through the reference depth map (paper Eq. 3-4).

    src_image (B, C, Hs, Ws); ref_depth (B, H, W); K (B, 3, 3) and world->camera E (B, 4, 4) of both views,
    each K at its own image's resolution. Returns the warped image (B, C, H, W) and the validity mask
    (B, H, W) bool: the reference pixel's 3D point lies in front of the source camera and projects inside
    the source image (pixel centres 0..Ws-1, 0..Hs-1, widened by ``BORDER_TOLERANCE_PX`` so that round-off
    does not drop border pixels; their sampling position is clamped onto the border). Invalid pixels are 0.
    Differentiable in ``ref_depth`` and ``src_image``.
    """
    b, h, w = ref_depth.shape
    hs, ws = src_image.shape[-2:]
    with full_precision(ref_depth):
        world = backproject(ref_depth, ref_intrinsic, ref_extrinsic).reshape(b, 3, h * w)
        uv, z = project(world, src_intrinsic, src_extrinsic)
    u, v = uv[:, 0], uv[:, 1]
    tol = BORDER_TOLERANCE_PX
    valid = (z > 1e-6) & (u >= -tol) & (u <= ws - 1 + tol) & (v >= -tol) & (v <= hs - 1 + tol)
    grid = normalize_pixels(uv.transpose(1, 2), hs, ws).clamp(-1.0, 1.0).reshape(b, h, w, 2)
    grid = torch.where(valid.reshape(b, h, w, 1), grid, torch.full_like(grid, -2.0))  # keep NaN/inf out
    warped = F.grid_sample(sampling_layout(src_image), grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return warped, valid.reshape(b, h, w)
