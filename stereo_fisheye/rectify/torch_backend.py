"""Batched remapping of rectified pairs on torch + kornia (``RectifiedRig.remap(..., backend="torch")``).

The maps are the ones :func:`stereo_fisheye.rectify_rig` built (the same as the OpenCV path);
they are moved to the device once and cached, and a whole batch of pairs is resampled with one
``kornia.geometry.transform.remap`` (``torch.nn.functional.grid_sample``) call per side.  Bicubic
interpolation there uses the same kernel as OpenCV's ``INTER_CUBIC`` (Keys, a = -0.75) and border
padding like ``BORDER_REPLICATE``, so the two paths agree to interpolation tolerance (OpenCV
rounds coordinates to 1/32 px and 8-bit weights to fixed point).

On the CPU the batch is resampled by OpenCV's kernel instead (``kernel="auto"``): ``grid_sample``'s
bicubic runs at about a quarter of ``cv2.remap``'s speed there (``benchmarks/bench_rectify.py``), so
a CPU batch gets the faster kernel and the same results as the OpenCV backend, in the layout and
type it came in; ``kernel="grid_sample"`` forces torch's kernel (what runs on a GPU), e.g. to test it.

torch and kornia are optional: they are imported here only, when this path is used.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import InputError

MODES = {"nearest": "nearest", "bilinear": "bilinear", "bicubic": "bicubic"}


def _import():
    try:
        import kornia.geometry.transform as kgt
        import torch
    except ImportError as exc:  # pragma: no cover - depends on the installation
        raise InputError(
            f"backend='torch' needs torch and kornia ({exc}); install them with pip install 'stereo-fisheye[torch]'"
        ) from exc
    return torch, kgt


def _to_batch(img, size: tuple[int, int], what: str, device, torch):
    """(tensor (N, C, H, W) float, how to convert back)."""
    w, h = size
    if isinstance(img, torch.Tensor):
        t = img
        if t.ndim == 2:
            layout = "t2"
            t = t[None, None]
        elif t.ndim == 3:
            layout = "t3"
            t = t[:, None]
        elif t.ndim == 4:
            layout = "t4"
        else:
            raise InputError(f"{what}: torch images must be (N, C, H, W), (N, H, W) or (H, W), got {tuple(t.shape)}")
        if tuple(t.shape[-2:]) != (h, w):
            raise InputError(
                f"{what}: images are {t.shape[-1]}x{t.shape[-2]} but the rig camera's image_size is {w}x{h}"
            )
        dev = t.device if device is None else torch.device(device)
        return t.to(dev), (layout, t.dtype, None)
    if not isinstance(img, np.ndarray):
        raise InputError(f"{what}: expected a NumPy array or a torch tensor, got {type(img).__name__}")
    if img.dtype == bool or not (np.issubdtype(img.dtype, np.integer) or np.issubdtype(img.dtype, np.floating)):
        raise InputError(f"{what}: expected an integer or float image, got dtype {img.dtype}")
    if img.dtype not in (np.uint8, np.uint16, np.int16, np.float32, np.float64):
        raise InputError(f"{what}: dtype {img.dtype} is not supported (uint8, uint16, int16, float32, float64)")
    if img.shape[:2] == (h, w) and img.ndim in (2, 3):
        layout = "hw" if img.ndim == 2 else "hwc"
        a = img[None]
    elif img.ndim in (3, 4) and img.shape[1:3] == (h, w):
        layout = "nhw" if img.ndim == 3 else "nhwc"
        a = img
    else:
        raise InputError(
            f"{what}: image shape {img.shape} does not match the rig camera's image_size {w}x{h} "
            "(expected (H, W), (H, W, C), (N, H, W) or (N, H, W, C))"
        )
    a = a[..., None] if a.ndim == 3 else a  # (N, H, W, C)
    dt = torch.float64 if img.dtype == np.float64 else torch.float32
    t = torch.from_numpy(np.ascontiguousarray(a)).to(device=torch.device(device or "cpu"), dtype=dt)
    return t.permute(0, 3, 1, 2), (layout, None, img.dtype)


def _from_batch(out, valid, how, torch):
    layout, tdtype, ndtype = how
    is_int = (tdtype is not None and not tdtype.is_floating_point) or (ndtype is not None and np.issubdtype(ndtype, np.integer))
    if is_int:
        if tdtype is not None:
            info = torch.iinfo(tdtype)
            out = out.round().clamp(info.min, info.max).to(tdtype)
        else:
            info = np.iinfo(ndtype)
            out = out.round().clamp(info.min, info.max)
    else:
        out = out.masked_fill(~valid, float("nan"))
        if tdtype is not None:
            out = out.to(tdtype)
    if is_int:
        out = out.masked_fill(~valid, 0)
    if layout.startswith("t"):
        return out[0, 0] if layout == "t2" else (out[:, 0] if layout == "t3" else out)
    a = out.permute(0, 2, 3, 1).cpu().numpy().astype(ndtype, copy=False)
    if layout == "hw":
        return a[0, ..., 0]
    if layout == "hwc":
        return a[0]
    if layout == "nhw":
        return a[..., 0]
    return a


def _maps(rect, side: str, device, dtype, torch):
    key = (side, str(device), str(dtype))
    if key not in rect._torch_cache:
        cx, cy = rect.cv_maps(side)
        mx = torch.from_numpy(cx).to(device=device, dtype=dtype)[None]
        my = torch.from_numpy(cy).to(device=device, dtype=dtype)[None]
        valid = torch.from_numpy(rect.valid[side]).to(device)[None, None]
        rect._torch_cache[key] = (mx, my, valid)
    return rect._torch_cache[key]


KERNELS = ("auto", "grid_sample")


def _on_cpu(img, device, torch) -> bool:
    if device is not None:
        return torch.device(device).type == "cpu"
    return not isinstance(img, torch.Tensor) or img.device.type == "cpu"


def _opencv_side(rect, side: str, img, interpolation: str, torch):
    """One side of a CPU batch through OpenCV's kernel, returned in the layout and type it came in;
    None where a tensor's type or layout has no OpenCV equivalent (then grid_sample does it)."""
    if not isinstance(img, torch.Tensor):
        return rect._remap_side(side, img, interpolation)
    w, h = rect.source_camera(side).image_size
    if img.dtype not in (torch.uint8, torch.int16, torch.float32, torch.float64) or img.ndim not in (2, 3, 4) \
            or tuple(img.shape[-2:]) != (h, w) or (img.ndim == 4 and img.shape[1] not in (1, 3, 4)):
        return None
    a = img.detach().cpu().contiguous().numpy()
    if img.ndim == 4:  # (N, C, H, W) -> (N, H, W, C)
        a = np.ascontiguousarray(a.transpose(0, 2, 3, 1))
        a = a[..., 0] if a.shape[-1] == 1 else a
    elif img.ndim == 2:
        a = a[None]
    out = rect._remap_side(side, a, interpolation)
    if img.ndim == 4:
        out = out[..., None] if out.ndim == 3 else out
        out = np.ascontiguousarray(out.transpose(0, 3, 1, 2))
    elif img.ndim == 2:
        out = out[0]
    return torch.from_numpy(out)


def remap_pair(rect, left, right, interpolation: str = "bicubic", device: Any = None, kernel: str = "auto"):
    """Resample batches of left and right images through a RectifiedRig's maps (see its ``remap``)."""
    if interpolation not in MODES:
        raise InputError(f"backend='torch' supports interpolation {tuple(MODES)}, got {interpolation!r}")
    if kernel not in KERNELS:
        raise InputError(f"kernel must be one of {KERNELS}, got {kernel!r}")
    torch, kgt = _import()
    if kernel == "auto" and _on_cpu(left, device, torch) and _on_cpu(right, device, torch):
        got = [_opencv_side(rect, s, im, interpolation, torch) for s, im in (("left", left), ("right", right))]
        if all(g is not None for g in got):
            return got[0], got[1]
    outs = []
    with torch.no_grad():
        for side, img in (("left", left), ("right", right)):
            cam = rect.source_camera(side)
            t, how = _to_batch(img, cam.image_size, f"{side} images", device, torch)
            work = t if t.dtype in (torch.float32, torch.float64) else t.float()
            mx, my, valid = _maps(rect, side, work.device, work.dtype, torch)
            out = kgt.remap(work, mx, my, mode=MODES[interpolation], padding_mode="border", align_corners=True)
            outs.append(_from_batch(out, valid, how, torch))
    return outs[0], outs[1]
