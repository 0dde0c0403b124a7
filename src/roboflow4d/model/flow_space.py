"""The coordinates the FlowDiT denoises: the world frame, or the start camera's image plane.

``world``: each point at each keyframe is its 3D position in metres (the paper).

``camera``: each point at each keyframe is ``(u - u_q, v - v_q, log z)``: its pixel in the start camera,
as a fraction of the image's width and height, relative to the point's own query pixel ``(u_q, v_q)``,
and the log of its depth along the optical axis. At the start keyframe the pixel part is then zero by
construction, so the network only has to infer each point's depth there, and afterwards the points'
motion in the image (which a patch encoder localises directly) and in depth. Without query points the
reference pixel is the training set's mean start pixel. Plans are mapped back to metres in the world frame
with the camera; a model trained in camera space keeps its training camera for when none is given.

Intrinsics here are *normalised*: the pixel intrinsics with their first row divided by the image width and
the second by its height, so one camera serves every image size.
"""

from __future__ import annotations

import torch

MIN_DEPTH = 1e-3  # metres; points behind or on the camera are clamped here before the log


def image_fractions(uv: torch.Tensor, image_hw: tuple[int, int]) -> torch.Tensor:
    """Pixel coordinates (..., 2) in an ``image_hw`` image -> fractions of its width and height."""
    return uv * uv.new_tensor([1.0 / image_hw[1], 1.0 / image_hw[0]])


def normalised_intrinsic(intrinsic: torch.Tensor, image_hw: tuple[int, int]) -> torch.Tensor:
    """Pixel intrinsics (..., 3, 3) of an ``image_hw`` image -> intrinsics in fractions of the image size."""
    scale = torch.tensor([1.0 / image_hw[1], 1.0 / image_hw[0], 1.0], dtype=intrinsic.dtype,
                         device=intrinsic.device)
    return intrinsic * scale[:, None]


def project_to_image(points: torch.Tensor, intrinsic: torch.Tensor,
                     extrinsic: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """World points (B, ..., 3) -> their pixels (B, ..., 2) in image fractions and their depths along the
    optical axis (B, ..., 1), clamped to MIN_DEPTH. ``intrinsic`` (B, 3, 3) normalised; ``extrinsic``
    (B, 3, 4) world -> camera."""
    flat = points.reshape(points.shape[0], -1, 3)
    cam = torch.einsum("bij,bmj->bmi", extrinsic[:, :, :3], flat) + extrinsic[:, None, :, 3]
    z = cam[..., 2:3].clamp_min(MIN_DEPTH)
    uv = torch.einsum("bij,bmj->bmi", intrinsic[:, :2], cam / z)
    return uv.view(*points.shape[:-1], 2), z.view(*points.shape[:-1], 1)


def world_to_camera_space(flow: torch.Tensor, reference_uv: torch.Tensor, intrinsic: torch.Tensor,
                          extrinsic: torch.Tensor) -> torch.Tensor:
    """World flows (B, N, K, 3) -> (u - u_ref, v - v_ref, log z) (B, N, K, 3).

    ``reference_uv`` (B, N, 2) in image fractions; ``intrinsic`` (B, 3, 3) normalised; ``extrinsic``
    (B, 3, 4) world -> camera."""
    uv, z = project_to_image(flow, intrinsic, extrinsic)
    return torch.cat([uv - reference_uv[:, :, None], z.log()], dim=-1)


def camera_space_to_world(x: torch.Tensor, reference_uv: torch.Tensor, intrinsic: torch.Tensor,
                          extrinsic: torch.Tensor) -> torch.Tensor:
    """The inverse of :func:`world_to_camera_space`: (B, N, K, 3) -> world flows in metres."""
    uv = x[..., :2] + reference_uv[:, :, None]
    rays = torch.cat([uv, torch.ones_like(uv[..., :1])], dim=-1)
    cam = torch.einsum("bij,bnkj->bnki", torch.linalg.inv(intrinsic), rays) * x[..., 2:3].exp()
    rotation, translation = extrinsic[:, :, :3], extrinsic[:, :, 3]
    return torch.einsum("bji,bnkj->bnki", rotation, cam - translation[:, None, None])
