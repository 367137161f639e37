"""The one patch sampler: OpenCV keypoints -> square support regions.

Training (``train/``) and inference (:class:`cvmrdesc.MRDescExtractor`) both cut patches here, so the
network always sees the same geometry, interpolation and border handling (a model may run fewer affine
shape iterations than its training patches had, where validation chose it: ``shape_iterations``).

Geometry: patch pixel ``(u, v)`` (integer, ``0 <= u, v < size``) maps to the image point

    kp.pt + s * R(angle) @ (u - c, v - c),   c = (size - 1) / 2,   s = support * kp.size / size

so the patch covers ``support * kp.size`` image pixels per side, centred on ``kp.pt`` (OpenCV's pixel
centre convention: pixel ``(0, 0)`` is centred at ``(0, 0)``). ``R(angle)`` turns the patch x axis onto
the keypoint direction; ``kp.angle`` grows clockwise on screen (y down), so rectifying with
``+kp.angle`` makes the patch invariant to in-plane rotation. An angle of -1 (OpenCV's "none") or
``oriented=False`` gives an upright patch.

Affine shape normalisation (``max_anisotropy > 1``): ``s * R(angle)`` becomes ``s * A @ R(phi)``, where
``A`` (symmetric, determinant 1) is the keypoint region's affine shape from Baumberg's iteration on the
second-moment matrix of image gradients, its axis ratio capped at ``max_anisotropy``, and ``phi`` keeps
the keypoint direction: the patch x axis still maps onto ``(cos angle, sin angle)`` in the image. A
plane seen obliquely then gives nearly the same patch in both views up to a rotation, which the
keypoint angle removes; the area covered, and so ``kp.size``, is unchanged.

Near the image border the shape is estimated partly on mirrored pixels, so it is less reliable there.

Anti-aliasing: each keypoint is sampled from the Gaussian pyramid level closest to its scale ``s``,
so a large support region is never point-sampled from the full-resolution image (with affine regions
the level follows the mean spacing ``s``; along the long axis the spacing is up to
``sqrt(max_anisotropy)`` times coarser). Bilinear
interpolation; pixels outside the image are mirrored (``cv2.BORDER_REFLECT_101``), which keeps local
statistics plausible where a support region crosses the border instead of adding a hard edge.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence

import cv2
import numpy as np

PATCH_SIZE = 96


def to_gray_float(image: np.ndarray) -> np.ndarray:
    """Convert an OpenCV image to a contiguous float32 grey image in [0, 1].

    uint8 images are divided by 255. uint16 and float32 images, whose intensity scale varies (12-bit
    sensors, floats in [0, 1] or in [0, 255], very dark renderings), are divided by their largest
    absolute value, so any scale gives the same grey image: the network's per-patch standardisation
    has a variance floor (1e-6) meant for [0, 1] intensities, under which dark patches would lose
    their contrast.

    Args:
        image: (H, W), (H, W, 1), (H, W, 3) BGR or (H, W, 4) BGRA; uint8, uint16 or float32 of any
            intensity scale. Any strides.

    Returns:
        (H, W) float32, C-contiguous (all zero for an all-zero image).

    Raises:
        TypeError: ``image`` is not a numpy array or has an unsupported dtype.
        ValueError: ``image`` is empty, has the wrong number of dimensions or channels, or holds
            non-finite values.
    """
    if image is None or not isinstance(image, np.ndarray):
        raise TypeError(f"image must be a numpy array, got {type(image).__name__}")
    if image.size == 0:
        raise ValueError(f"image is empty (shape {image.shape})")
    if image.ndim not in (2, 3):
        raise ValueError(f"image must be (H, W) or (H, W, C), got shape {image.shape}")
    channels = 1 if image.ndim == 2 else image.shape[2]
    if channels not in (1, 3, 4):
        raise ValueError(f"image must have 1, 3 (BGR) or 4 (BGRA) channels, got {channels}")
    if image.dtype not in (np.uint8, np.uint16, np.float32):
        raise TypeError(f"image dtype must be uint8, uint16 or float32, got {image.dtype}")
    if image.dtype == np.float32 and not np.isfinite(image).all():
        raise ValueError("image holds NaN or infinite values")
    image = np.ascontiguousarray(image)
    if image.dtype == np.float32:
        # scaled before the colour conversion, whose weighted sum could overflow near float32's limit
        peak = np.abs(image[..., :3] if channels == 4 else image).max()  # alpha is no intensity
        image = image / peak if peak > 0 else image
    if channels == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    elif channels == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
    gray = image.reshape(image.shape[0], image.shape[1]).astype(np.float32)
    if image.dtype == np.uint8:
        gray *= np.float32(1.0 / 255.0)
    elif image.dtype == np.uint16:
        gray /= np.float32(max(float(gray.max()), 1.0))
    return np.ascontiguousarray(gray)


def keypoint_geometry(keypoints: Sequence[cv2.KeyPoint]) -> np.ndarray:
    """Read ``(x, y, size, angle)`` from OpenCV keypoints, checking each one.

    Args:
        keypoints: sequence of ``cv2.KeyPoint``.

    Returns:
        (N, 4) float64: x, y (pixels), size (pixels, diameter), angle (degrees, clockwise; -1 = none).

    Raises:
        TypeError: an item is not a ``cv2.KeyPoint``.
        ValueError: a coordinate or size is NaN or infinite, or a size is not positive.
    """
    geometry = np.empty((len(keypoints), 4), np.float64)
    for i, kp in enumerate(keypoints):
        if not isinstance(kp, cv2.KeyPoint):
            raise TypeError(f"keypoints[{i}] is {type(kp).__name__}, not cv2.KeyPoint")
        geometry[i] = (kp.pt[0], kp.pt[1], kp.size, kp.angle)
    if not np.isfinite(geometry).all():
        bad = int(np.flatnonzero(~np.isfinite(geometry).all(axis=1))[0])
        raise ValueError(f"keypoints[{bad}] has a NaN or infinite coordinate, size or angle")
    if (geometry[:, 2] <= 0).any():
        bad = int(np.flatnonzero(geometry[:, 2] <= 0)[0])
        raise ValueError(f"keypoints[{bad}].size is {geometry[bad, 2]}; it must be > 0")
    return geometry


# Affine shape estimation (Baumberg's iteration, with VLFeat's covdet proportions): the second-moment
# matrix of gradients at derivative scale sigma, integrated over a Gaussian window of 3 sigma, on a grid
# reaching 9 sigma (sigma = kp.size / 2, the keypoint's blob scale)
_SHAPE_RADIUS = 10  # grid half-side in grid pixels
_SHAPE_EXTENT = 9.0  # grid half-side in units of sigma
_SHAPE_DERIVATIVE = 1.0  # derivative sigma in units of sigma
_SHAPE_INTEGRATION = 3.0  # integration-window sigma in units of sigma
_SHAPE_KERNEL_RADIUS = 3  # grid pixels each side of the derivative kernels
_SHAPE_CHUNK = 2048  # keypoints per estimation pass: bounds its memory (about 7 MB per grid stack)
# Baumberg iterations of the training scenes (every shipped model's); a model's metadata may ask for others
# at inference (``cvmrdesc.shape_iterations``, chosen on validation; docs/MODEL.md, "Shape iterations")
SHAPE_ITERATIONS = 3
# grids of at most this side are cut by one cv2.remap per pyramid level instead of one warpAffine each: 128
# grids of 27 (the shape estimate's) took 0.20 ms against 0.50, and 0.45 against 1.16 ms in two threads at
# once, since the loop's per-call overhead holds the GIL; at 48 and above the maps cost more than the loop
_REMAP_SIDE = 32
_REMAP_ROWS = 32_000  # OpenCV's remap takes images of fewer than 32,767 rows


def rotation_matrices(theta: np.ndarray | float) -> np.ndarray:
    """(...) radians -> (..., 2, 2) rotations turning the x axis onto (cos, sin); a scalar gives one 2 x 2."""
    cos, sin = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([cos, -sin], -1), np.stack([sin, cos], -1)], -2)


def tilt_stretches(tilt: float, directions: int) -> np.ndarray:
    """(directions, 2, 2) symmetric maps of determinant 1 that stretch a region by the axis ratio ``tilt``
    along directions spread evenly over 180 degrees (the first along x): the views of a plane tilted by
    ``arccos(1 / tilt)`` about each of them, as ASIFT simulates. Applied on the right of an affine shape,
    ``shape @ stretch``, they stretch the region within its normalised frame, its area kept."""
    if not tilt >= 1:
        raise ValueError(f"tilt must be >= 1, got {tilt}")
    turns = rotation_matrices(np.pi * np.arange(directions) / max(directions, 1))
    return turns @ np.diag([np.sqrt(tilt), 1 / np.sqrt(tilt)]) @ turns.transpose(0, 2, 1)


def normalised_angles(theta: np.ndarray, shapes: np.ndarray) -> np.ndarray:
    """(N,) keypoint directions (radians, image) -> (N,) radians of the same directions in each region's
    affine-normalised frame (``shapes``: (N, 2, 2) rows of :meth:`PatchSampler.affine_shapes`)."""
    direction = np.linalg.solve(shapes, np.stack([np.cos(theta), np.sin(theta)], -1)[..., None])[..., 0]
    return np.arctan2(direction[:, 1], direction[:, 0])


def image_angles(omega: np.ndarray, shapes: np.ndarray) -> np.ndarray:
    """The inverse of :func:`normalised_angles`: (N,) radians in the normalised frames -> (N,) radians in
    the image."""
    direction = (shapes @ np.stack([np.cos(omega), np.sin(omega)], -1)[..., None])[..., 0]
    return np.arctan2(direction[:, 1], direction[:, 0])


def symmetric_eigen(matrices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigen-decomposition of (N, 2, 2) symmetric positive definite matrices, in closed form.

    ``np.linalg.eigh`` calls LAPACK once per matrix, which costs more than the arithmetic on a 2 x 2.

    Returns:
        values (N, 2) float64, larger first, and rotations (N, 2, 2) whose columns are the matching
        unit eigenvectors: ``matrices == rotations @ diag(values) @ rotations.T``.
    """
    a, b, c = matrices[:, 0, 0], matrices[:, 0, 1], matrices[:, 1, 1]
    larger = (a + c) / 2 + np.hypot((a - c) / 2, b)
    # the smaller as det / larger: mean - radius would cancel when the two differ by orders of magnitude
    values = np.stack([larger, (a * c - b * b) / larger], -1)
    return values, rotation_matrices(0.5 * np.arctan2(2 * b, a - c))


def _symmetric_power(matrices: np.ndarray, power: float) -> np.ndarray:
    """(N, 2, 2) symmetric positive definite -> their ``power``-th matrix power."""
    values, vectors = symmetric_eigen(matrices)
    return (vectors * values[:, None, :] ** power) @ vectors.transpose(0, 2, 1)


def _gaussian_kernels(sigma: float, radius: int) -> tuple[np.ndarray, np.ndarray]:
    """1D Gaussian (sum 1) and its derivative as correlation kernels (unit response to a unit ramp),
    length 2 * radius + 1."""
    t = np.arange(-radius, radius + 1, dtype=np.float64)
    g = np.exp(-0.5 * (t / sigma) ** 2)
    g /= g.sum()
    dg = t * g / (t * t * g).sum()
    return g.astype(np.float32), dg.astype(np.float32)


def _remap_grids(image: np.ndarray, maps: np.ndarray, side: int) -> np.ndarray:
    """(N, side, side) float32 grids of ``image``: grid pixel (u, v) -> ``maps[k] @ (u, v, 1)``, bilinear, as
    warpAffine with ``WARP_INVERSE_MAP`` samples them (to float32 rounding of the coordinates)."""
    u = np.arange(side, dtype=np.float32)
    m = maps.astype(np.float32)[:, :, :, None, None]  # (N, 2, 3, 1, 1)
    xy = m[:, :, 0] * u[None, None, :] + (m[:, :, 1] * u[:, None] + m[:, :, 2])  # (N, 2, side, side)
    xy = xy.reshape(len(maps), 2, side * side)  # a grid per row: remap takes fewer than 32,767 rows
    rows = [
        cv2.remap(image, part[:, 0].copy(), part[:, 1].copy(), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
        for part in np.split(xy, range(_REMAP_ROWS, len(xy), _REMAP_ROWS))
    ]
    return np.concatenate(rows).reshape(len(maps), side, side)


class PatchSampler:
    """Cuts rectified support regions from one image; the pyramid is built once and grown on demand.

    One sampler may be called from several threads at once (:meth:`MRDescExtractor.compute` samples
    chunks of keypoints in parallel): the pyramid grows under a lock, and nothing else is shared.

    Args:
        gray: (H, W) float32 grey image (see :func:`to_gray_float`).
        support: side of the support region in units of ``kp.size``.
        oriented: rectify by ``kp.angle``; False gives upright patches.
        patch_size: output side in pixels.
        max_anisotropy: when > 1, each support region is first normalised by its affine shape (the
            ellipse of the local second-moment matrix, area kept), its axis ratio capped at this value;
            1 keeps the square region.
        shape_iterations: Baumberg iterations of the shape estimate (>= 1); the shipped models were
            trained with the default, and each model's metadata says how many it runs with.
    """

    def __init__(
        self,
        gray: np.ndarray,
        support: float,
        oriented: bool = True,
        patch_size: int = PATCH_SIZE,
        max_anisotropy: float = 1.0,
        shape_iterations: int = SHAPE_ITERATIONS,
    ):
        if gray.dtype != np.float32 or gray.ndim != 2:
            raise ValueError(f"gray must be (H, W) float32, got {gray.shape} {gray.dtype}")
        if not support > 0:
            raise ValueError(f"support must be > 0, got {support}")
        if not max_anisotropy >= 1:
            raise ValueError(f"max_anisotropy must be >= 1, got {max_anisotropy}")
        if shape_iterations < 1:
            raise ValueError(f"shape_iterations must be >= 1, got {shape_iterations}")
        self.support = float(support)
        self.oriented = oriented
        self.patch_size = patch_size
        self.max_anisotropy = float(max_anisotropy)
        self.shape_iterations = shape_iterations
        self._levels = [gray]
        self._levels_lock = threading.Lock()
        self._max_level = max(0, int(np.log2(max(1, min(gray.shape) // 8))))

    def describable(self, geometry: np.ndarray, max_anisotropy: float | None = None) -> np.ndarray:
        """Which keypoints have a support region that shows the image.

        A region shows nothing of the image when its circumscribed circle (the square's, stretched by
        up to ``sqrt(max_anisotropy)`` along an axis) misses the image rectangle, or when one patch
        pixel would span more than the whole image; sampling it would give mirrored or constant
        content that can look like a real patch.

        Args:
            geometry: (N, 4) float: x, y, size, angle per keypoint.
            max_anisotropy: the axis-ratio cap of the regions to check, the sampler's when None (1: the
                square regions, which show the image less often than affine ones).

        Returns:
            (N,) bool.
        """
        geometry = np.asarray(geometry, np.float64).reshape(-1, 4)
        height, width = self._levels[0].shape
        x, y, size = geometry[:, 0], geometry[:, 1], geometry[:, 2]
        cap = self.max_anisotropy if max_anisotropy is None else max_anisotropy
        radius = self.support * size / 2 * np.sqrt(2 * cap)
        dx = np.maximum(np.maximum(-0.5 - x, x - (width - 0.5)), 0.0)
        dy = np.maximum(np.maximum(-0.5 - y, y - (height - 0.5)), 0.0)
        meets = np.hypot(dx, dy) <= radius
        return meets & (self.support * size / self.patch_size <= max(height, width))

    def _level(self, index: int) -> np.ndarray:
        with self._levels_lock:  # two threads growing it at once would append a level twice
            while len(self._levels) <= index:
                self._levels.append(cv2.pyrDown(self._levels[-1]))
            return self._levels[index]

    def _warp(self, x: np.ndarray, y: np.ndarray, linear: np.ndarray, side: int, finer: int = 0) -> np.ndarray:
        """Sample ``side`` x ``side`` grids: grid pixel (u, v) -> (x, y) + linear @ (u - c, v - c).

        ``linear`` is (N, 2, 2) in image pixels per grid pixel; each grid is read from the pyramid level
        nearest its pixel spacing ``sqrt(|det linear|)``, or ``finer`` levels below it.
        """
        n = len(x)
        out = np.empty((n, side, side), np.float32)
        if n == 0:
            return out
        spacing = np.sqrt(np.abs(linear[:, 0, 0] * linear[:, 1, 1] - linear[:, 0, 1] * linear[:, 1, 0]))
        level = np.floor(np.log2(np.maximum(spacing, 1e-12)) + 0.5) - finer
        level = np.clip(level, 0, self._max_level).astype(int)
        factor = 2.0**level  # pyrDown's pixel i sits on pixel 2i of the level below
        c = (side - 1) / 2.0
        # inverse maps (grid pixel -> level pixel): one warpAffine per grid builds no per-pixel map
        # arrays, measured 1.3x faster than one remap over stacked maps for 96-pixel patches
        maps = np.empty((n, 2, 3))
        maps[:, :, :2] = linear / factor[:, None, None]
        maps[:, :, 2] = np.stack([x, y], -1) / factor[:, None] - c * maps[:, :, :2].sum(-1)
        levels = [self._level(lev) for lev in range(level.max() + 1)]
        if side <= _REMAP_SIDE:
            for lev in np.unique(level):
                rows = np.flatnonzero(level == lev)
                out[rows] = _remap_grids(levels[lev], maps[rows], side)
            return out
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        for k in range(n):
            cv2.warpAffine(levels[level[k]], maps[k], (side, side), out[k], flags, cv2.BORDER_REFLECT_101)
        return out

    def affine_shapes(self, geometry: np.ndarray) -> np.ndarray:
        """Affine shapes of the keypoints' regions, each estimated on its own (any chunking gives the
        same rows).

        Args:
            geometry: (N, 4) float: x, y, size, angle per keypoint.

        Returns:
            (N, 2, 2) float64 symmetric, determinant 1, axis ratio at most ``max_anisotropy``: the map
            from the normalised frame to the image, so ``shape @ circle`` is the region's ellipse.
        """
        geometry = np.asarray(geometry, np.float64).reshape(-1, 4)
        if len(geometry) <= _SHAPE_CHUNK:
            return self._affine_shapes(geometry)
        chunks = range(0, len(geometry), _SHAPE_CHUNK)
        return np.concatenate([self._affine_shapes(geometry[k : k + _SHAPE_CHUNK]) for k in chunks])

    def _affine_shapes(self, geometry: np.ndarray) -> np.ndarray:
        n = len(geometry)
        shapes = np.tile(np.eye(2), (n, 1, 1))
        if n == 0 or self.max_anisotropy == 1:
            return shapes
        x, y, sigma = geometry[:, 0], geometry[:, 1], geometry[:, 2] / 2.0
        r, m = _SHAPE_RADIUS, _SHAPE_KERNEL_RADIUS
        spacing = _SHAPE_EXTENT * sigma / r  # image pixels per grid pixel
        g, dg = _gaussian_kernels(_SHAPE_DERIVATIVE * r / _SHAPE_EXTENT, m)
        t = np.arange(-r, r + 1) / (_SHAPE_INTEGRATION * r / _SHAPE_EXTENT)
        # the window's square root weights each gradient once, so the moments are dot products of rows
        root_window = np.exp(-0.25 * (t[:, None] ** 2 + t[None, :] ** 2)).astype(np.float32)
        limit = np.sqrt(self.max_anisotropy)  # det 1: axis ratio = largest eigenvalue squared
        side = 2 * (r + m) + 1
        for _ in range(self.shape_iterations):
            # filtering the grids stacked into one tall image is exact on each grid's inner part
            # one level finer than the grid spacing: the pyramid's blur is round in the image, so it
            # would bias the shapes toward round (an 8 x 4 blob measured 1.74:1, 1.93:1 one level finer)
            stack = self._warp(x, y, spacing[:, None, None] * shapes, side, finer=1).reshape(n * side, side)
            gx, gy = (
                (
                    cv2.sepFilter2D(stack, cv2.CV_32F, kx, ky).reshape(n, side, side)[:, m:-m, m:-m] * root_window
                ).reshape(n, -1)
                for kx, ky in ((dg, g), (g, dg))
            )
            moment = np.empty((n, 2, 2))
            moment[:, 0, 0] = np.einsum("ij,ij->i", gx, gx)
            moment[:, 0, 1] = moment[:, 1, 0] = np.einsum("ij,ij->i", gx, gy)
            moment[:, 1, 1] = np.einsum("ij,ij->i", gy, gy)
            det = moment[:, 0, 0] * moment[:, 1, 1] - moment[:, 0, 1] ** 2
            textured = det > 1e-12 * np.maximum(np.trace(moment, axis1=1, axis2=2), 1e-30) ** 2
            moment[textured] /= np.sqrt(det[textured])[:, None, None]
            moment[~textured] = np.eye(2)  # flat or one-directional: keep the current shape
            # the region's gradients are isotropic once mapped through shape @ moment^(-1/2)
            updated = shapes @ _symmetric_power(moment, -0.5)
            values, vectors = symmetric_eigen(updated @ updated.transpose(0, 2, 1))
            values = np.sqrt(np.maximum(values, 1e-12))
            values /= np.sqrt(values.prod(-1, keepdims=True))
            values = np.clip(values, 1 / limit, limit)
            shapes = (vectors * values[:, None, :]) @ vectors.transpose(0, 2, 1)
        return shapes

    def __call__(self, geometry: np.ndarray, shapes: np.ndarray | None = None) -> np.ndarray:
        """Sample patches.

        Args:
            geometry: (N, 4) float: x, y, size, angle per keypoint, as from :func:`keypoint_geometry`.
            shapes: (N, 2, 2) rows of :meth:`affine_shapes` for these keypoints, when already estimated
                (the estimate is vectorised: one call for many small batches is faster); estimated
                here when None. Ignored when ``max_anisotropy`` is 1.

        Returns:
            (N, P, P) float32 patches, row i for keypoint i.
        """
        geometry = np.asarray(geometry, np.float64).reshape(-1, 4)
        x, y, size, angle = geometry.T
        theta = np.where(self.oriented & (angle != -1), np.deg2rad(angle), 0.0)
        if self.max_anisotropy == 1:
            linear = rotation_matrices(theta)
        else:
            if shapes is None:
                shapes = self.affine_shapes(geometry)
            elif shapes.shape != (len(geometry), 2, 2):
                raise ValueError(
                    f"shapes must be ({len(geometry)}, 2, 2) for {len(geometry)} keypoints, got {shapes.shape}"
                )
            # keep the keypoint direction: the patch x axis maps onto (cos theta, sin theta) in the image
            linear = shapes @ rotation_matrices(normalised_angles(theta, shapes))
        scale = self.support * size / self.patch_size  # image pixels per patch pixel
        return self._warp(x, y, scale[:, None, None] * linear, self.patch_size)
