"""Circle fits against the true circles of walls drawn here, with the sector refinement off and on.

The walls are drawn with numpy's own generator (not the kernel's random stream) and scored by
the circle they were drawn from; the bounds come from the statistics of the drawn points (the
covariance of a least-squares centre at the truth), computed here with numpy, never from the
kernel. The geometric fit is checked against scipy's least squares on its own inliers.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares

from furnace_wall.tasks.circles import fit_circles

TWO_PI = 2.0 * np.pi
BAND_M = 0.10
NOISE_M = 0.003
WINDOW_M = 1.0
SECTORS = 36
#: a centre error past this many standard deviations of the estimate is a failure
SIGMAS = 6.0


def draw_wall(rng: np.random.Generator, centre: np.ndarray, radius_m: float, n: int, *,
              arc_rad: tuple[float, float] = (0.0, TWO_PI),
              lumps: tuple[tuple[float, float, float], ...] = (),
              pipe: tuple[float, float] | None = None, junk: float = 0.1,
              scanner: tuple[float, float] = (0.3, -0.2)) -> tuple[np.ndarray, np.ndarray]:
    """Section points of one plane and which of them lie on the true circle's wall.

    Parameters
    ----------
    centre, radius_m
        The true circle (metres).
    n
        Wall points drawn on the arc ``arc_rad`` (radians), noise ``NOISE_M`` along the radius.
    lumps
        ``(angle_rad, width_rad, depth_m)``: the wall there is ``depth_m`` nearer the axis.
    pipe
        ``(angle_rad, radius_m)`` of an inner pipe ``0.5 m`` inside the wall (within the sector
        window): ``n / 10`` points on it, and the wall points it hides from a scanner at
        ``centre + scanner`` removed.
    junk
        Fraction of ``n`` drawn uniformly over the square of side 2.4 r about the centre.

    Returns
    -------
    xy : ndarray, shape (m, 2)
        The points, shuffled.
    on_wall : ndarray of bool, shape (m,)
        The points drawn on the true circle (not on a lump, the pipe or junk).
    """
    t = rng.uniform(arc_rad[0], arc_rad[1], n)
    rr = radius_m + rng.normal(0.0, NOISE_M, n)
    on_wall = np.ones(n, dtype=bool)
    for angle, width, depth in lumps:
        inside = np.abs((t - angle + np.pi) % TWO_PI - np.pi) <= width / 2
        rr[inside] -= depth
        on_wall &= ~inside
    wall = np.c_[centre[0] + rr * np.cos(t), centre[1] + rr * np.sin(t)]
    parts = []
    if pipe is not None:
        angle, p_r = pipe
        pc = centre + (radius_m - 0.5) * np.array([np.cos(angle), np.sin(angle)])
        s = centre + np.asarray(scanner)
        d = wall - s
        f = np.clip(((pc - s) @ d.T) / np.sum(d * d, axis=1), 0.0, 1.0)
        seen = np.hypot(*(s + f[:, None] * d - pc).T) > p_r
        wall, on_wall = wall[seen], on_wall[seen]
        tp = rng.uniform(0.0, TWO_PI, n // 10)
        parts.append(np.c_[pc[0] + p_r * np.cos(tp), pc[1] + p_r * np.sin(tp)]
                     + rng.normal(0.0, NOISE_M, (n // 10, 2)))
    nj = int(junk * n)
    parts.append(np.c_[rng.uniform(centre[0] - 1.2 * radius_m, centre[0] + 1.2 * radius_m, nj),
                       rng.uniform(centre[1] - 1.2 * radius_m, centre[1] + 1.2 * radius_m, nj)])
    xy = np.concatenate([wall, *parts])
    flag = np.concatenate([on_wall, np.zeros(len(xy) - len(wall), dtype=bool)])
    order = rng.permutation(len(xy))
    return xy[order], flag[order]


def fit_one(xy: np.ndarray, *, sector_window_m: float) -> tuple[np.ndarray, float]:
    fits = fit_circles(xy, np.array([0, len(xy)]), np.zeros(1), band_m=BAND_M,
                       sector_window_m=sector_window_m)
    assert fits.ok[0]
    return fits.center[0], float(fits.radius_m[0])


def _rows(directions: np.ndarray) -> np.ndarray:
    """Rows (cos, sin, 1) of the linearised distance of a point in direction phi from a
    circle whose centre moves by (dx, dy) and radius by dr: -(cos dx + sin dy + dr)."""
    return np.c_[np.cos(directions), np.sin(directions), np.ones_like(directions)]


def centre_sd(directions: np.ndarray, variances: np.ndarray) -> float:
    """Standard deviation (metres, along the worst direction) of an unweighted least-squares
    circle centre from points at ``directions`` (radians) whose radial errors have
    ``variances`` (m^2): the sandwich covariance (J^T J)^-1 J^T S J (J^T J)^-1."""
    j = _rows(directions)
    inv = np.linalg.inv(j.T @ j)
    cov = inv @ (j.T * variances) @ j @ inv
    return float(np.sqrt(np.linalg.eigvalsh(cov[:2, :2]).max()))


def band_fit_sd(xy: np.ndarray, centre: np.ndarray, radius_m: float) -> float:
    """The centre's standard deviation of a geometric fit to the band's inliers about the true
    circle (the wall, and the junk that falls in the band), residuals taken at the truth."""
    d = xy - centre
    dist = np.hypot(d[:, 0], d[:, 1])
    res = dist - radius_m
    inl = np.abs(res) <= BAND_M
    return centre_sd(np.arctan2(d[inl, 1], d[inl, 0]), res[inl] ** 2)


def sector_fit_sd(xy: np.ndarray, on_wall: np.ndarray, centre: np.ndarray) -> float:
    """The centre's standard deviation of an algebraic circle through one median point per
    10 degree sector of the true wall (sectors of at least 3 wall points): a median of k
    points of noise sigma has a standard deviation of about 1.2533 sigma / sqrt(k)."""
    d = xy[on_wall] - centre
    phi = np.arctan2(d[:, 1], d[:, 0])
    k = np.floor((phi + np.pi) / (TWO_PI / SECTORS)).astype(int) % SECTORS
    counts = np.bincount(k, minlength=SECTORS)
    used = np.flatnonzero(counts >= 3)
    mid = -np.pi + (used + 0.5) * TWO_PI / SECTORS
    return centre_sd(mid, (1.2533 * NOISE_M) ** 2 / counts[used])


def geometric_fit_scipy(xy: np.ndarray, start: tuple[float, float, float]) -> np.ndarray:
    """(cx, cy, r) minimising the sum of squared point-to-circle distances (scipy's trust
    region solver, from ``start``)."""
    def res(p: np.ndarray) -> np.ndarray:
        return np.hypot(xy[:, 0] - p[0], xy[:, 1] - p[1]) - p[2]

    sol = least_squares(res, np.asarray(start, dtype=float), xtol=1e-15, ftol=1e-15, gtol=1e-15)
    return sol.x


def naive_sector_circle(xy: np.ndarray, centre: np.ndarray, radius_m: float) -> np.ndarray:
    """The sector step as its description reads, with no outlier re-fit: one point per 10
    degree sector about ``centre`` at the median radius and mean angle of the points within
    ``WINDOW_M`` of the circle, and an algebraic circle (numpy least squares) through them;
    (cx, cy, r)."""
    d = xy - centre
    dist = np.hypot(d[:, 0], d[:, 1])
    near = np.abs(dist - radius_m) <= WINDOW_M
    d, dist = d[near], dist[near]
    phi = np.arctan2(d[:, 1], d[:, 0])
    k = np.floor((phi + np.pi) / (TWO_PI / SECTORS)).astype(int) % SECTORS
    pts = []
    for s in range(SECTORS):
        sel = k == s
        if sel.sum() < 3:
            continue
        u = d[sel] / dist[sel, None]
        mean_phi = np.arctan2(u[:, 1].sum(), u[:, 0].sum())
        pts.append(np.median(dist[sel]) * np.array([np.cos(mean_phi), np.sin(mean_phi)]))
    p = np.array(pts)
    # x^2 + y^2 + D x + E y + F = 0 in the least-squares sense
    a = np.c_[p, np.ones(len(p))]
    sol = np.linalg.lstsq(a, -(p ** 2).sum(axis=1), rcond=None)[0]
    c = -0.5 * sol[:2]
    return np.array([*(centre + c), np.sqrt(c @ c - sol[2])])


WALLS = {
    "plain": {},
    "lump": {"lumps": ((1.0, np.radians(20.0), 0.45),)},
    "occluder": {"pipe": (4.2, 0.15)},
    "arc": {"arc_rad": (0.7, 0.7 + np.radians(200.0))},
    "lump-occluder-arc": {"lumps": ((1.9, np.radians(20.0), 0.45),), "pipe": (3.0, 0.15),
                          "arc_rad": (0.7, 0.7 + np.radians(220.0))},
}


def _case(name: str, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    rng = np.random.default_rng([seed, len(name)])
    centre = rng.uniform(-60.0, 60.0, 2)
    radius = float(rng.uniform(4.0, 7.0))
    xy, on_wall = draw_wall(rng, centre, radius, 3000, **WALLS[name])
    return xy, on_wall, centre, radius


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("name", list(WALLS))
def test_ransac_and_least_squares_find_the_true_circle(name: str, seed: int) -> None:
    """Sector refinement off: the centre is within the scatter of a least-squares fit."""
    xy, _, centre, radius = _case(name, seed)
    got_c, got_r = fit_one(xy, sector_window_m=0.0)
    sd = band_fit_sd(xy, centre, radius)
    assert np.hypot(*(got_c - centre)) <= SIGMAS * sd
    assert abs(got_r - radius) <= SIGMAS * sd * 2.0  # the radius is twice as loose on an arc


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("name", list(WALLS))
def test_sector_refinement_finds_the_true_circle(name: str, seed: int) -> None:
    """Sector refinement on: the centre is within the scatter of a circle through the true
    wall's sector medians (lumps and occluders are the refinement's to drop)."""
    xy, on_wall, centre, radius = _case(name, seed)
    got_c, got_r = fit_one(xy, sector_window_m=WINDOW_M)
    sd = sector_fit_sd(xy, on_wall, centre)
    assert np.hypot(*(got_c - centre)) <= SIGMAS * sd
    assert abs(got_r - radius) <= SIGMAS * sd * 2.0


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("name", ["plain", "arc", "lump-occluder-arc"])
def test_geometric_fit_is_the_least_squares_circle_of_its_inliers(name: str, seed: int) -> None:
    """Without sector refinement the circle minimises the squared distances of the points in
    its band (scipy's solver, started at the kernel's answer, does not move it)."""
    xy, _, _, _ = _case(name, seed)
    got_c, got_r = fit_one(xy, sector_window_m=0.0)
    d = np.hypot(xy[:, 0] - got_c[0], xy[:, 1] - got_c[1])
    inl = xy[np.abs(d - got_r) <= BAND_M]
    ref = geometric_fit_scipy(inl, (*got_c, got_r))
    np.testing.assert_allclose([*got_c, got_r], ref, rtol=0, atol=1e-7)


@pytest.mark.parametrize("seed", range(4))
def test_outlier_refit_drops_a_lump(seed: int) -> None:
    """A 0.45 m lump over 20 degrees moves one sector median by 0.45 m: a circle through every
    sector (the step without its 3-MAD re-fit) is centimetres off, the kernel's is not."""
    rng = np.random.default_rng([seed, 45])
    centre = rng.uniform(-60.0, 60.0, 2)
    radius = float(rng.uniform(4.0, 7.0))
    angle = float(rng.uniform(0.0, TWO_PI))
    xy, on_wall = draw_wall(rng, centre, radius, 4000,
                            lumps=((angle, np.radians(20.0), 0.45),), junk=0.0)
    sd = sector_fit_sd(xy, on_wall, centre)
    without = naive_sector_circle(xy, centre, radius)
    assert np.hypot(*(without[:2] - centre)) > 0.005  # the wall is one the re-fit is for
    got_c, got_r = fit_one(xy, sector_window_m=WINDOW_M)
    assert np.hypot(*(got_c - centre)) <= SIGMAS * sd
    assert np.hypot(*(got_c - centre)) < 0.05 * np.hypot(*(without[:2] - centre))
    assert abs(got_r - radius) <= SIGMAS * sd * 2.0
