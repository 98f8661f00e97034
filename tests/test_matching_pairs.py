"""Pair selection from POS footprints: linear in the block size, every along- and cross-strip neighbour."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from adjustment.rotation import rotation_from_angles
from matching.pairs import (PairOptions, PairSelectionError, clip_convex, convex_hull, footprint_margin,
                            ground_footprints, polygon_area, select_pairs)
from sample_data.block import TEST1, simulate_block


def _pos_inputs(sim):
    """Centres and rotations from the (noisy, biased) POS of a simulated block, as the pipeline has them."""
    pos = sim.block.pos
    R = rotation_from_angles(*pos.angles_rad.T)
    return pos.antenna_xyz_m, R


@pytest.fixture(scope="module")
def sim_test1():
    return simulate_block(TEST1)


def _neighbours(sim):
    """Along-strip (next two images) and cross-strip (nearest image of the next strip) pairs of the truth."""
    along, across = set(), set()
    c = sim.truth.centers_m
    for s, strip in enumerate(sim.strips):
        for k in range(len(strip)):
            for d in (1, 2):
                if k + d < len(strip):
                    along.add(tuple(sorted((strip[k], strip[k + d]))))
        if s + 1 < len(sim.strips):
            nxt = np.array(sim.strips[s + 1])
            for i in strip:
                j = int(nxt[np.argmin(np.abs(c[nxt, 0] - c[i, 0]))])
                across.add(tuple(sorted((i, j))))
    return along, across


def test_footprints_pairs_test1_layout(sim_test1):
    centers, R = _pos_inputs(sim_test1)
    n = len(centers)
    ps = select_pairs(n, centers_m=centers, R=R, camera=sim_test1.block.camera, z_m=TEST1.terrain_mean_m)
    assert ps.method == "pos_footprints"
    got = {tuple(p) for p in ps.pairs.tolist()}
    along, across = _neighbours(sim_test1)
    assert along <= got, f"missing along-strip pairs {sorted(along - got)[:5]}"
    assert across <= got, f"missing cross-strip pairs {sorted(across - got)[:5]}"
    per_image = ps.pairs_per_image(n)
    # 2 + 2 along the strip and at most 4 + 4 in the neighbouring strips at 61 % / 32 % overlap
    assert per_image.max() <= 12
    assert per_image.min() >= 4
    # overlap of consecutive images is the forward overlap (61 %, less the random tilts and crab)
    first = sim_test1.strips[0]
    i = np.flatnonzero((ps.pairs[:, 0] == min(first[3], first[4])) & (ps.pairs[:, 1] == max(first[3], first[4])))
    assert ps.overlap[i[0]] == pytest.approx(TEST1.forward_overlap, abs=0.06)


def test_pairs_grow_linearly(sim_test1):
    """Twice the strips and images: the pairs per image and the candidates per image stay the same."""
    big = simulate_block(replace(TEST1, n_strips=18, images_per_strip=42, seed=3, points_per_footprint=2, n_check=4))
    counts = []
    for sim in (sim_test1, big):
        centers, R = _pos_inputs(sim)
        ps = select_pairs(len(centers), centers_m=centers, R=R, camera=sim.block.camera, z_m=50.0)
        counts.append((len(centers), len(ps), ps.n_candidates))
    (n1, p1, c1), (n2, p2, c2) = counts
    assert n2 == 4 * n1
    assert p2 / n2 == pytest.approx(p1 / n1, rel=0.1)
    assert c2 / n2 == pytest.approx(c1 / n1, rel=0.15)
    assert c2 < 0.02 * n2 * (n2 - 1) / 2  # nothing like all pairs was tested


def test_footprint_on_dem_and_plane_agree_for_flat_dem(sim_test1):
    centers, R = _pos_inputs(sim_test1)
    cam = sim_test1.block.camera
    flat = ground_footprints(centers[:5], R[:5], cam, z_m=50.0)
    dem = ground_footprints(centers[:5], R[:5], cam, dem=lambda x, y: np.full(np.shape(x), 50.0))
    np.testing.assert_allclose(dem, flat, atol=1e-9)
    # a nadir image's footprint is the format at photo scale, less the margin
    side = (cam.format_mm[0] - 2 * footprint_margin(cam, PairOptions().footprint_margin_mm)) * 1e-3 * TEST1.photo_scale
    area = abs(polygon_area(convex_hull(flat[0])))
    assert area == pytest.approx(side**2, rel=0.06)


def test_polygon_clipping_known_area():
    sq = np.array([[0, 0], [2, 0], [2, 2], [0, 2]], float)
    shifted = sq + [1.0, 1.0]
    assert polygon_area(clip_convex(sq, shifted)) == pytest.approx(1.0)
    assert len(clip_convex(sq, sq + [5.0, 0.0])) == 0


def test_fallbacks_say_so(sim_test1):
    centers, _ = _pos_inputs(sim_test1)
    ps = select_pairs(len(centers), centers_m=centers, options=PairOptions(spatial_neighbours=6))
    assert ps.method == "spatial" and "no POS attitudes" in ps.note
    assert ps.pairs_per_image(len(centers)).min() >= 6
    ex = select_pairs(12)
    assert ex.method == "exhaustive" and len(ex) == 66 and "quadratic" in ex.note
    with pytest.raises(PairSelectionError, match="exhaustive_max_images"):
        select_pairs(500)


def test_bad_attitude_names_the_image(sim_test1):
    centers, R = _pos_inputs(sim_test1)
    R = R.copy()
    R[3] = rotation_from_angles(np.radians(80.0), 0.0, 0.0)
    ids = sim_test1.block.image_ids
    with pytest.raises(PairSelectionError, match=ids[3]):
        select_pairs(len(centers), centers_m=centers, R=R, camera=sim_test1.block.camera, z_m=50.0, image_ids=ids)


def test_the_default_footprint_margin_scales_with_small_formats():
    """5 mm on a film frame, 5 % of the shorter side on a small sensor (5 mm left nothing of a drone's 6.17 x
    4.63 mm format); a given margin is used as it is, and one that leaves nothing names the option."""
    from dataclasses import replace

    from adjustment.camera import Camera
    from matching.pairs import film_outline_mm

    film = Camera(name="film", focal_mm=153.0, format_mm=(230.0, 230.0))
    drone = replace(film, focal_mm=4.5, format_mm=(6.17, 4.63))
    assert footprint_margin(film, None) == 5.0 and footprint_margin(drone, None) == pytest.approx(0.2315)
    assert np.abs(film_outline_mm(drone)).max(axis=0) == pytest.approx([3.085 - 0.2315, 2.315 - 0.2315])
    assert footprint_margin(drone, 1.0) == 1.0
    with pytest.raises(PairSelectionError, match=r"\[matching\] footprint_margin_mm"):
        film_outline_mm(drone, 3.0)


def test_images_without_a_position_are_paired_with_every_other_image():
    """A block where some images have no POS row: spatial pairs among the others, every pair of the unknown."""
    rng = np.random.default_rng(4)
    C = np.column_stack([np.arange(30) * 100.0, rng.normal(0, 5, 30), np.full(30, 1000.0)])
    C[[3, 17]] = np.nan
    sel = select_pairs(30, centers_m=C, options=PairOptions(spatial_neighbours=4))
    pairs = {tuple(p) for p in sel.pairs.tolist()}
    for u in (3, 17):
        assert all((min(u, j), max(u, j)) in pairs for j in range(30) if j != u)
    known = [p for p in pairs if 3 not in p and 17 not in p]
    assert known and all(abs(a - b) <= 6 for a, b in known)  # neighbours along the strip only
    with pytest.raises(PairSelectionError, match="without a POS position"):
        select_pairs(30, centers_m=C, options=PairOptions(exhaustive_max_images=5))


def test_an_image_without_pos_keeps_the_others_footprints_and_predictions(sim_test1):
    """A POS with attitudes where one image has no row: the pairs among the others are their footprint pairs
    with the POS prediction; the image without POS is paired with every other image, without a prediction."""
    from matching.block import BlockMatchOptions, PosGuide, View, _pairs

    b = sim_test1.block
    n = 30
    C = np.array(b.pos.antenna_xyz_m[:n], float)
    R = rotation_from_angles(*np.asarray(b.pos.angles_rad[:n], float).T)
    views = [View(b.image_ids[i], None, None, 1000) for i in range(n)]
    opts = BlockMatchOptions()
    full = PosGuide(centers_m=C, R=R, z_mean_m=50.0, sigma_xyz_m=0.05, sigma_angle_rad=1e-4)
    sel_full, pred_full = _pairs(views, b.camera, opts, full)
    C2, R2 = C.copy(), R.copy()
    C2[7], R2[7] = np.nan, np.nan
    sel, preds = _pairs(views, b.camera, opts, replace(full, centers_m=C2, R=R2))
    got = {tuple(p): q for p, q in zip(sel.pairs.tolist(), preds)}
    assert all((min(7, j), max(7, j)) in got and got[(min(7, j), max(7, j))] is None for j in range(n) if j != 7)
    kept = {tuple(p) for p in sel_full.pairs.tolist() if 7 not in p}
    assert kept and all(p in got and got[p] is not None for p in kept)
    assert sel.method == "pos_footprints" and "without POS" in sel.note
