"""Why a user cannot be served above the limit: where it is, relative to the LER and the array.

A precoder's user power at or below the threshold has a geometric cause more
often than a method's: the user is inside the LER; in its *shadow* (the LER
lies between the array and the user, so every beam towards the user crosses
it); in front of it (between the array and the LER, in the LER's direction:
the wedge the paper's Fig. 5 shows dark); behind the array's radiating
half-space; or too far for the limit (with absolute powers, even MRT delivers
less than the limit there). What remains is a user near the LER, whose beam
the array cannot separate from it at this limit.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numba import njit
from numpy.typing import NDArray

from nearfield.points import FloatArray

Cause = Literal["inside", "shadow", "behind", "too_far", "in_front", "near"]


@njit(cache=True, nogil=True)
def _ray_samples(
    points_wl: FloatArray, centre: FloatArray, ray: FloatArray, tolerance_wl: float
) -> tuple[bool, bool]:
    """Return ``(between, beyond)`` of :func:`ray_samples`: one pass over the samples, early out."""
    length2 = ray[0] * ray[0] + ray[1] * ray[1] + ray[2] * ray[2]
    if length2 == 0.0:
        return False, False
    limit = tolerance_wl * tolerance_wl
    between = False
    beyond = False
    for q in range(points_wl.shape[0]):
        ox = points_wl[q, 0] - centre[0]
        oy = points_wl[q, 1] - centre[1]
        oz = points_wl[q, 2] - centre[2]
        along = (ox * ray[0] + oy * ray[1] + oz * ray[2]) / length2
        if along <= 0.0 or along == 1.0:
            continue
        dx = ox - along * ray[0]
        dy = oy - along * ray[1]
        dz = oz - along * ray[2]
        if dx * dx + dy * dy + dz * dz <= limit:
            if along < 1.0:
                between = True
            else:
                beyond = True
            if between and beyond:
                break
    return between, beyond


#: Samples per block of the ray test: each block's bounding sphere lets it be skipped whole.
RAY_BLOCK = 64


@dataclass(frozen=True)
class RayBlocks:
    """Bounding spheres of consecutive blocks of :data:`RAY_BLOCK` LER samples (wavelengths).

    Samples come in grid order, so consecutive ones lie close together: a ray far
    from a block's sphere is far from every sample in it.
    """

    centres: FloatArray
    radii: FloatArray


def ray_blocks(points_wl: FloatArray) -> RayBlocks:
    """Return the :class:`RayBlocks` of the samples ``points_wl`` ``(Q, 3)``, in their order."""
    points = np.asarray(points_wl, dtype=np.float64)
    count = -(-points.shape[0] // RAY_BLOCK)
    centres = np.empty((count, 3))
    radii = np.empty(count)
    for b in range(count):
        block = points[b * RAY_BLOCK : (b + 1) * RAY_BLOCK]
        centres[b] = block.mean(axis=0)
        radii[b] = np.sqrt(np.max(np.sum((block - centres[b]) ** 2, axis=1)))
    return RayBlocks(np.ascontiguousarray(centres), radii)


_BLOCKS: weakref.WeakKeyDictionary[Any, RayBlocks] = weakref.WeakKeyDictionary()


def basis_ray_blocks(basis: Any) -> RayBlocks:
    """Return the :class:`RayBlocks` of a basis' samples (``basis.points_wl``), made once."""
    cached = _BLOCKS.get(basis)
    if cached is None:
        cached = ray_blocks(basis.points_wl)
        _BLOCKS[basis] = cached
    return cached


@njit(cache=True, nogil=True)
def _ray_samples_many(
    points_wl: FloatArray,
    centres: FloatArray,
    radii: FloatArray,
    centre: FloatArray,
    rays: FloatArray,
    tolerance_wl: float,
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Return :func:`_ray_samples` of every ray (row of ``rays``), in one compiled call.

    A block of samples whose bounding sphere (``centres``, ``radii``) lies farther
    than the tolerance from the ray's line holds no sample within it, and is
    skipped: by the triangle inequality, with a margin (1e-9 of the distances) far
    above the rounding of either distance, so the answers are the full pass's.
    So is a block that can only give the answer already found: its samples' positions
    along the ray (1 at the user) lie within ``radius / |ray|`` of its centre's, so a
    block wholly before the user can only be ``between`` and one wholly past it only
    ``beyond`` (a user in the LER's shadow, whose ray crosses it, is then decided by
    the first block that shadows it, not by every block near the ray).
    """
    n_rays, n_points = rays.shape[0], points_wl.shape[0]
    between = np.zeros(n_rays, dtype=np.bool_)
    beyond = np.zeros(n_rays, dtype=np.bool_)
    for u in range(n_rays):
        ray = rays[u]
        length2 = ray[0] * ray[0] + ray[1] * ray[1] + ray[2] * ray[2]
        if length2 == 0.0:
            continue
        length = math.sqrt(length2)
        for b in range(radii.size):
            ox = centres[b, 0] - centre[0]
            oy = centres[b, 1] - centre[1]
            oz = centres[b, 2] - centre[2]
            along = (ox * ray[0] + oy * ray[1] + oz * ray[2]) / length2
            if between[u] or beyond[u]:
                spread = radii[b] + 1e-9 * (math.sqrt(ox * ox + oy * oy + oz * oz) + radii[b])
                spread = spread / length + 1e-9 * (abs(along) + 1.0)
                if (between[u] or along - spread >= 1.0) and (beyond[u] or along + spread <= 1.0):
                    continue
            dx = ox - along * ray[0]
            dy = oy - along * ray[1]
            dz = oz - along * ray[2]
            reach = radii[b] + tolerance_wl
            reach += 1e-9 * (math.sqrt(ox * ox + oy * oy + oz * oz) + reach)
            if dx * dx + dy * dy + dz * dz > reach * reach:
                continue
            start = b * RAY_BLOCK
            stop = min(start + RAY_BLOCK, n_points)
            near, far = _ray_samples(points_wl[start:stop], centre, ray, tolerance_wl)
            between[u] |= near
            beyond[u] |= far
            if between[u] and beyond[u]:
                break
    return between, beyond


def ray_samples_many(
    elements_wl: FloatArray,
    points_wl: FloatArray,
    users_wl: FloatArray,
    tolerance_wl: float,
    blocks: RayBlocks | None = None,
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Return :func:`ray_samples` of every user of ``users_wl`` ``(U, 3)``: two ``(U,)`` arrays.

    ``blocks``: the samples' :class:`RayBlocks` if already made (:func:`basis_ray_blocks`).
    """
    centre = np.ascontiguousarray(elements_wl.mean(axis=0))
    rays = np.ascontiguousarray(np.asarray(users_wl, dtype=np.float64).reshape(-1, 3) - centre)
    points = np.ascontiguousarray(points_wl, dtype=np.float64)
    if blocks is None:
        blocks = ray_blocks(points)
    return _ray_samples_many(
        points, blocks.centres, blocks.radii, centre, rays, float(tolerance_wl)
    )


def ray_samples(
    elements_wl: FloatArray,
    points_wl: FloatArray,
    user_wl: FloatArray,
    tolerance_wl: float,
    blocks: RayBlocks | None = None,
) -> tuple[bool, bool]:
    """Return whether LER samples lie on the ray from the array's centre to the user.

    ``(between, beyond)``: samples strictly between the centre and the user (the
    LER shadows the user), and past the user on the same ray (the user stands in
    front of the LER as the array sees it). A sample within ``tolerance_wl`` of
    the ray counts (the LER's sampling step, so that a ray crossing the sampled
    region is seen). Positions ``(N, 3)``, ``(Q, 3)`` and ``(3,)`` in wavelengths.
    One compiled pass over the blocks of samples near the ray (:class:`RayBlocks`);
    :func:`ray_samples_many` for many users in one call.
    """
    between, beyond = ray_samples_many(elements_wl, points_wl, user_wl, tolerance_wl, blocks)
    return bool(between[0]), bool(beyond[0])


def weak_user_cause(
    *,
    inside: bool,
    behind: bool,
    shadow: bool,
    in_front: bool,
    mrt_power: float,
    threshold: float,
) -> Cause:
    """Return the likeliest cause of a user power at or below the threshold (linear powers).

    ``mrt_power`` is what MRT would deliver to the user (``||a_us||^2``), in the
    threshold's unit: below it, no precoder can exceed the threshold there.
    """
    if inside:
        return "inside"
    if behind:
        return "behind"
    if mrt_power <= threshold or not math.isfinite(mrt_power):
        return "too_far"
    if shadow:
        return "shadow"
    if in_front:
        return "in_front"
    return "near"


#: Past this many metres from the array a position is suspect (a unit mix-up, a typo).
FAR_M = 100.0
#: Without a metre scale: this many wavelengths past the array's Fraunhofer distance.
FAR_PAST_FRAUNHOFER_WL = 1000.0


def far_distance_wl(element_box: FloatArray, wavelength_m: float | None) -> tuple[float, float]:
    """Return ``(far, fraunhofer)``: past ``far`` wavelengths a position is suspect.

    ``far`` is :data:`FAR_M` metres when the wavelength is known, else
    :data:`FAR_PAST_FRAUNHOFER_WL` wavelengths past the array's Fraunhofer
    distance ``fraunhofer = 2 D^2`` (``D`` the aperture in wavelengths, from the
    elements' bounding box ``(2, 3)``), where the array no longer focuses in range.
    O(1): computed once per request, not per user.
    """
    fraunhofer_wl = 2.0 * float(np.sum((element_box[1] - element_box[0]) ** 2))
    if wavelength_m is not None:
        return FAR_M / wavelength_m, fraunhofer_wl
    return fraunhofer_wl + FAR_PAST_FRAUNHOFER_WL, fraunhofer_wl


def distance_note(
    what: str, distance_wl: float, fraunhofer_wl: float, wavelength_m: float | None
) -> str:
    """Return the warning of ``what``, ``distance_wl`` from the array (past ``far``).

    It names both units, since a coordinate in the wrong unit is the usual cause.
    """
    if wavelength_m is not None:
        where = f"{distance_wl * wavelength_m:.4g} m ({distance_wl:.4g} wavelengths)"
    else:
        where = f"{distance_wl:.4g} wavelengths"
    return (
        f"{what} is {where} from the array's centre (its Fraunhofer distance 2 D^2 / lambda "
        f"is {fraunhofer_wl:.4g} wavelengths): check the coordinates' unit"
    )
