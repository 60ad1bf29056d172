"""Deterioration regions of a difference map: band-wise labelling, exact partial sums, merge.

A **region** (docs/design.md, data flow) is a connected set of observed pixels past the repair
depth, of one kind: *wearing* (difference ``d >= +min_depth_m``) or *scaffolding*
(``d <= -min_depth_m``); the two kinds are labelled separately.

The rules, per kind. ``M`` = observed pixels past the depth, ``H`` = observed *healthy* pixels
(the other observed ones), ``N`` = unobserved (NaN) pixels; ``dil`` / ``ero`` = dilation /
erosion by the (2 g + 1) x (2 g + 1) square (clipped at the map's top and bottom, periodic in
theta), ``g = gap_px``; ``dist_X`` = chessboard distance (pixels) to the nearest pixel of X.

- **connectivity** (holes between sparse points must not split a region): the components, with
  8-connectivity, of ``B = M | (N & dil(M))``, the mask bridged across unobserved pixels only (an
  observed healthy pixel never bridges): mask pixels up to 2 g + 1 pixels apart across NaN are
  joined; regions separated by observed healthy pixels, or by more than 2 g + 1 unobserved ones,
  stay apart. A component without a pixel of ``M`` is not a region.
- **filled footprint**: ``M`` plus three kinds of unobserved pixels, each belonging to the
  component of ``B`` it lies in or touches:

  1. the gaps between mask pixels: ``N & ero(dil(M))`` (the NaN pixels of the closing of ``M``),
     which fills NaN gaps up to 2 g pixels wide and ends at the outermost mask pixels;
  2. the rim: NaN pixels nearer the mask than the healthy wall, ``dist_M <= g`` and
     ``dist_M < dist_H <= 2 g``, so between a region's last sparse points and the first healthy
     ones the footprint ends half-way (the closing alone would end at the last points and
     under-report a sparse region by half a point spacing all round); next to a large
     unobserved area (no healthy pixel within 2 g) the footprint does not grow into it;
  3. the holes: each 4-connected set of the other NaN pixels that touches neither the top nor
     the bottom row of the map nor an observed healthy pixel and whose neighbours all belong to
     the footprint of one region (a NaN area of any size surrounded by the region).

  Observed healthy pixels are never part of a region.
- **pixel area** on the reference surface r = R(theta, z), at the pixel centre:
  ``R * pixel_theta_rad * pixel_z_m * sqrt(1 + R_z^2 + (R_theta / R)^2)`` (m^2).
- **numbers** (``Region``): ``area_m2`` = area of the filled footprint; ``mean_depth_m`` =
  area-weighted mean |d| of the observed pixels; ``volume_m3`` = sum of |d| x area over the
  observed pixels plus ``mean_depth_m`` x the filled pixels' area (= ``mean_depth_m * area_m2``:
  unobserved pixels count with the region's mean depth); ``max_depth_m`` = max |d| (depths are
  positive numbers, along the reference normal as the map is); ``n_pixels`` = observed pixels,
  ``n_filled`` = filled ones; the **centroid** is area-weighted over the filled footprint, in the
  unrolled (theta, z) plane, theta wrapped to [0, 2 pi); ``bbox`` = ``[theta_min_rad, z_min_m,
  theta_max_rad, z_max_m]`` of the footprint's pixel *edges*. A region that crosses theta = 0 is
  one region; its bbox then has ``theta_min_rad > theta_max_rad`` (it runs from theta_min up
  through 2 pi = 0 to theta_max). A region that closes round the whole wall (a ring) or spans
  all of it has theta bounds ``[0, 2 pi]``; a ring's centroid theta is the area-weighted
  circular mean. Regions with ``area_m2 < min_area_m2`` are dropped.

Bands and the exact merge
-------------------------
The map may be 400 megapixels, so it is never labelled whole. It is cut into bands of whole
columns (full height); each band is labelled on its own with ``halo = 2 g`` columns of each
neighbour (periodic in theta) around it, which makes every pixel class above the same in the band
as on the whole map (the closing and ``dist_H <= 2 g`` look at most 2 g columns away). A band's
components and holes that touch neither of its border columns are finished in the band; the
others (*partials*) go to :func:`merge_partials` with the labels of the band's two border
columns, which joins partials touching across each band border (8-connectivity for components,
4 for holes; the last band's right border touches the first band's left: theta is periodic)
with union-finds that also track each partial's column offset (0, or +- n_theta across the
wrap), which unrolls a region crossing theta = 0 and detects rings (a cycle with a non-zero
offset).

The partial sums are **exact**: every pixel's contributions (area, |d| x area, area x row,
area x column, area x cos/sin theta) are rounded once to integers in units of 2^-48 (m^2, m^3,
...) and summed in wide integers (two int64 words; Python ints in the merge), so the sums do
not depend on how the map is cut: :func:`regions_of_map` gives identical regions, bit for bit,
for any band width, including one band (the whole map). The one rounding per pixel is below
1e-8 of a 1 mm pixel's area.

The modules: :mod:`~furnace_wall.tasks.regions.grid` (the grid, the rule, the bands),
:mod:`~furnace_wall.tasks.regions.labelling` (one band's classes, components and holes),
:mod:`~furnace_wall.tasks.regions.measures` (exact sums, records, one band's partials) and
:mod:`~furnace_wall.tasks.regions.merging` (the merge, the numbering, a whole map in memory).
"""

from furnace_wall.tasks.regions.grid import (
    DEFAULT_GAP_M,
    DEFAULT_MIN_AREA_M2,
    DEFAULT_MIN_DEPTH_M,
    KINDS,
    RegionGrid,
    RegionRule,
    band_layout,
    gap_pixels,
    halo_columns,
    pixel_area_m2,
)
from furnace_wall.tasks.regions.labelling import (
    BandLabels,
    active_row_runs,
    chessboard_distance,
    label_band,
    square_filter,
)
from furnace_wall.tasks.regions.measures import (
    BandPartials,
    Parts,
    Region,
    accumulate_pixels,
    band_partials,
)
from furnace_wall.tasks.regions.merging import (
    merge_partials,
    number_regions,
    regions_of_map,
)

__all__ = [
    "DEFAULT_GAP_M",
    "DEFAULT_MIN_AREA_M2",
    "DEFAULT_MIN_DEPTH_M",
    "KINDS",
    "BandLabels",
    "BandPartials",
    "Parts",
    "Region",
    "RegionGrid",
    "RegionRule",
    "accumulate_pixels",
    "active_row_runs",
    "band_layout",
    "band_partials",
    "chessboard_distance",
    "gap_pixels",
    "halo_columns",
    "label_band",
    "merge_partials",
    "number_regions",
    "pixel_area_m2",
    "regions_of_map",
    "square_filter",
]
