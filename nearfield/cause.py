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
from typing import Literal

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


@njit(cache=True, nogil=True)
def _ray_samples_many(
    points_wl: FloatArray, centre: FloatArray, rays: FloatArray, tolerance_wl: float
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Return :func:`_ray_samples` of every ray (row of ``rays``), in one compiled call."""
    between = np.zeros(rays.shape[0], dtype=np.bool_)
    beyond = np.zeros(rays.shape[0], dtype=np.bool_)
    for u in range(rays.shape[0]):
        between[u], beyond[u] = _ray_samples(points_wl, centre, rays[u], tolerance_wl)
    return between, beyond


def ray_samples_many(
    elements_wl: FloatArray, points_wl: FloatArray, users_wl: FloatArray, tolerance_wl: float
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Return :func:`ray_samples` of every user of ``users_wl`` ``(U, 3)``: two ``(U,)`` arrays."""
    centre = np.ascontiguousarray(elements_wl.mean(axis=0))
    rays = np.ascontiguousarray(np.asarray(users_wl, dtype=np.float64).reshape(-1, 3) - centre)
    points = np.ascontiguousarray(points_wl, dtype=np.float64)
    return _ray_samples_many(points, centre, rays, float(tolerance_wl))


def ray_samples(
    elements_wl: FloatArray, points_wl: FloatArray, user_wl: FloatArray, tolerance_wl: float
) -> tuple[bool, bool]:
    """Return whether LER samples lie on the ray from the array's centre to the user.

    ``(between, beyond)``: samples strictly between the centre and the user (the
    LER shadows the user), and past the user on the same ray (the user stands in
    front of the LER as the array sees it). A sample within ``tolerance_wl`` of
    the ray counts (the LER's sampling step, so that a ray crossing the sampled
    region is seen). Positions ``(N, 3)``, ``(Q, 3)`` and ``(3,)`` in wavelengths.
    One compiled pass over the samples (35,301 of them in 0.05 ms);
    :func:`ray_samples_many` for many users in one call.
    """
    between, beyond = ray_samples_many(elements_wl, points_wl, user_wl, tolerance_wl)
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
