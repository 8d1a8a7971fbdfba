"""Credible regions (ETI, HPD), subset tests, scenarios and the ambiguity-set API."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from riskmpc.agents.estimation import AmbiguitySet, BoxRegion, HPDRegion, credible_region
from riskmpc.envs.model import CartPoleModel

pytestmark = pytest.mark.in_process  # runs riskmpc in this process only (conftest.py)

MODEL = CartPoleModel()
SUPPORT = (MODEL.prior_low, MODEL.prior_high)


def gaussian_cloud(n=4000, seed=0, mean=(0.25, 0.6), std=(0.03, 0.05), rho=0.6):
    cov = np.array([[std[0] ** 2, rho * std[0] * std[1]], [rho * std[0] * std[1], std[1] ** 2]])
    return np.random.default_rng(seed).multivariate_normal(mean, cov, n), np.asarray(mean), cov


def mass(region, particles, weights):
    return float(weights[region.contains(particles)].sum())


@pytest.mark.parametrize("level", [0.5, 0.9, 0.99])
@pytest.mark.parametrize("weighted", [False, True])
def test_eti_box_has_joint_mass_level_and_equal_tails(level, weighted):
    pts, _, _ = gaussian_cloud()
    rng = np.random.default_rng(1)
    w = rng.dirichlet(np.ones(len(pts))) if weighted else np.full(len(pts), 1 / len(pts))
    region = credible_region(pts, w, level, "eti")
    assert isinstance(region, BoxRegion)
    assert level <= mass(region, pts, w) <= level + 0.01
    for d in range(2):
        below = w[pts[:, d] < region.low[d]].sum()
        above = w[pts[:, d] > region.high[d]].sum()
        assert abs(below - above) <= 2 * w.max() + 1e-12


def test_eti_box_of_independent_uniforms_uses_per_axis_level_sqrt_l():
    pts = np.random.default_rng(2).random((20000, 2))
    region = credible_region(pts, np.full(20000, 1 / 20000), 0.9, "eti")
    tail = (1 - np.sqrt(0.9)) / 2
    np.testing.assert_allclose(region.low, [tail, tail], atol=0.006)
    np.testing.assert_allclose(region.high, [1 - tail, 1 - tail], atol=0.006)


def test_hpd_of_a_gaussian_is_its_mahalanobis_ellipse():
    pts, mean, cov = gaussian_cloud(8000, seed=3)
    w = np.full(len(pts), 1 / len(pts))
    region = credible_region(pts, w, 0.9, "hpd", support=SUPPORT)
    assert isinstance(region, HPDRegion)
    assert 0.9 <= mass(region, pts, w) <= 0.93
    probe = np.random.default_rng(4).multivariate_normal(mean, 4 * cov, 4000)
    d2 = np.einsum("ni,ij,nj->n", probe - mean, np.linalg.inv(cov), probe - mean)
    radius2 = chi2.ppf(0.9, 2)
    inside, outside = d2 < 0.75 * radius2, d2 > 1.3 * radius2
    assert region.contains(probe[inside]).mean() > 0.98
    assert region.contains(probe[outside]).mean() < 0.02


def test_hpd_of_two_modes_leaves_out_the_gap_the_eti_box_covers():
    a, _, _ = gaussian_cloud(3000, 5, mean=(0.15, 0.4), rho=0.0)
    b, _, _ = gaussian_cloud(3000, 6, mean=(0.4, 0.8), rho=0.0)
    pts = np.vstack([a, b])
    w = np.full(len(pts), 1 / len(pts))
    gap = np.array([0.275, 0.6])
    assert credible_region(pts, w, 0.9, "eti").contains(gap)
    hpd = credible_region(pts, w, 0.9, "hpd", support=SUPPORT)
    assert not hpd.contains(gap)
    assert hpd.contains([0.15, 0.4]) and hpd.contains([0.4, 0.8])


def test_hpd_region_stays_within_the_support_or_the_particles():
    """Near the edge of the prior (m >= 0.05) the KDE spills over; the region does not."""
    pts, _, _ = gaussian_cloud(2000, seed=15, mean=(0.06, 0.6), std=(0.02, 0.05))
    pts = pts[MODEL.in_support(pts)]
    w = np.full(len(pts), 1 / len(pts))
    low, high = credible_region(pts, w, 0.95, "hpd").bounding_box()
    assert np.all(low >= pts.min(0)) and np.all(high <= pts.max(0))
    low, _ = credible_region(pts, w, 0.95, "hpd", support=SUPPORT).bounding_box()
    assert np.all(low >= MODEL.prior_low) and low[0] < pts[:, 0].min() + 0.01


@pytest.mark.parametrize("kind", ["eti", "hpd"])
def test_a_collapsed_cloud_gives_a_point_like_region(kind):
    pts, w = np.tile([0.2, 0.5], (100, 1)), np.full(100, 0.01)
    region = credible_region(pts, w, 0.9, kind)
    assert region.contains([0.2, 0.5]) and region.is_subset_of(region)
    assert region.diameter < 1e-5 and len(region.scenarios(9)) >= 1
    assert region.contains(region.scenarios(9)).all()


def test_box_geometry():
    box = BoxRegion([0.1, 0.3], [0.4, 0.7], level=0.9)
    assert box.diameter == pytest.approx(0.5) and box.radius == pytest.approx(0.25)
    assert box.contains([[0.1, 0.3], [0.4, 0.7], [0.25, 0.5]]).all()
    assert not box.contains([[0.09, 0.5], [0.25, 0.71]]).any()
    assert np.array_equal(np.stack(box.bounding_box()), [[0.1, 0.3], [0.4, 0.7]])
    assert box.contains(np.zeros((3, 5, 2))).shape == (3, 5)


def test_hpd_geometry_matches_brute_force_over_its_cells():
    pts, _, _ = gaussian_cloud(2000, seed=7)
    region = credible_region(pts, np.full(2000, 1 / 2000), 0.8, "hpd", support=SUPPORT)
    lows, highs = region.boxes()
    corners = np.concatenate([lows, highs, np.stack([lows[:, 0], highs[:, 1]], -1),
                              np.stack([highs[:, 0], lows[:, 1]], -1)])
    brute = np.max(np.linalg.norm(corners[:, None] - corners[None], axis=-1))
    assert region.diameter == pytest.approx(brute, rel=1e-12)
    low, high = region.bounding_box()
    assert np.array_equal(low, lows.min(0)) and np.array_equal(high, highs.max(0))
    centres = 0.5 * (lows + highs)
    assert region.contains(centres).all()
    assert not region.contains([low - 1e-6, high + 1e-6]).any()


def test_subset_tests_are_exact_for_boxes():
    outer = BoxRegion([0.1, 0.3], [0.4, 0.7])
    assert BoxRegion([0.1, 0.3], [0.4, 0.7]).is_subset_of(outer)  # equal sets
    assert BoxRegion([0.2, 0.4], [0.3, 0.5]).is_subset_of(outer)
    assert not BoxRegion([0.2, 0.4], [0.4000001, 0.5]).is_subset_of(outer)
    assert not outer.is_subset_of(BoxRegion([0.2, 0.4], [0.3, 0.5]))


def test_subset_tests_with_hpd_regions_are_sound():
    pts, _, _ = gaussian_cloud(3000, seed=8)
    w = np.full(3000, 1 / 3000)
    small = credible_region(pts, w, 0.5, "hpd", support=SUPPORT)
    large = credible_region(pts, w, 0.95, "hpd", support=SUPPORT)
    assert small.is_subset_of(BoxRegion(*small.bounding_box()))
    low, high = small.bounding_box()
    assert not small.is_subset_of(BoxRegion(low + 1e-4, high))
    assert small.is_subset_of(large) and not large.is_subset_of(small)
    # soundness: whenever a subset is claimed, dense points of the cells are inside
    rng = np.random.default_rng(9)
    for seed in range(6):
        a = credible_region(*gaussian_cloud(1500, seed)[:1], np.full(1500, 1 / 1500), 0.6,
                            "hpd", support=SUPPORT)
        b = credible_region(*gaussian_cloud(1500, seed + 50)[:1], np.full(1500, 1 / 1500),
                            0.9, "hpd", support=SUPPORT)
        lows, highs = a.boxes()
        probe = rng.uniform(np.repeat(lows, 20, 0), np.repeat(highs, 20, 0))
        assert a.is_subset_of(b) <= bool(b.contains(probe).all())
    cell_low, cell_high = (arr[0] for arr in large.boxes())
    assert BoxRegion(cell_low + 1e-9, cell_high - 1e-9).is_subset_of(large)
    assert not BoxRegion(*large.bounding_box()).is_subset_of(large)


def test_restricted_to_lies_in_both():
    a = BoxRegion([0.1, 0.3], [0.4, 0.7])
    both = a.restricted_to(BoxRegion([0.2, 0.2], [0.5, 0.5]))
    assert np.array_equal(both.low, [0.2, 0.3]) and np.array_equal(both.high, [0.4, 0.5])
    assert a.restricted_to(BoxRegion([0.45, 0.2], [0.5, 0.5])) is None
    pts, _, _ = gaussian_cloud(2000, seed=10)
    hpd = credible_region(pts, np.full(2000, 1 / 2000), 0.9, "hpd", support=SUPPORT)
    box = BoxRegion([0.2, 0.5], [0.5, 1.0])
    cut = hpd.restricted_to(box)
    assert cut.is_subset_of(hpd) and cut.is_subset_of(box)
    with pytest.raises(ValueError, match="same kind"):
        a.restricted_to(hpd)


@pytest.mark.parametrize("kind", ["eti", "hpd"])
@pytest.mark.parametrize("n", [1, 4, 5, 9, 16])
def test_scenarios_are_inside_deterministic_and_at_most_n(kind, n):
    pts, _, _ = gaussian_cloud(2000, seed=11)
    region = credible_region(pts, np.full(2000, 1 / 2000), 0.9, kind, support=SUPPORT)
    s = region.scenarios(n)
    assert 1 <= len(s) <= n and s.shape[1] == 2
    assert region.contains(s).all()
    assert np.array_equal(s, region.scenarios(n))
    assert len(np.unique(s, axis=0)) == len(s)


def test_box_scenarios_are_corners_edges_and_centre():
    box = BoxRegion([0.0, 0.0], [1.0, 2.0])
    assert np.array_equal(box.scenarios(1), [[0.5, 1.0]])
    assert {tuple(p) for p in box.scenarios(4)} == {(0, 0), (0, 2), (1, 0), (1, 2)}
    assert {tuple(p) for p in box.scenarios(5)} == {(0, 0), (0, 2), (1, 0), (1, 2), (0.5, 1)}
    assert len(box.scenarios(9)) == 9 and (0.5, 1.0) in {tuple(p) for p in box.scenarios(9)}


def plan_cost(thetas, plan, x0):
    """Cost of a fixed force plan under each theta (the MPC's inner objective)."""
    x = np.broadcast_to(x0, (len(thetas), 4))
    total = np.zeros(len(thetas))
    for u in plan:
        total += MODEL.stage_cost(x, u)
        x = MODEL.step(x, u, thetas)
    return total + MODEL.stage_cost(x, 0.0)


@pytest.mark.parametrize("kind,tolerance", [("eti", 0.001), ("hpd", 0.025)])
def test_worst_case_over_scenarios_is_close_to_the_dense_worst_case(kind, tolerance):
    pts, _, _ = gaussian_cloud(3000, seed=12, std=(0.08, 0.12))
    region = credible_region(pts, np.full(3000, 1 / 3000), 0.9, kind, support=SUPPORT)
    plan = np.array([4.0, -6.0, 8.0, 2.0, -3.0])
    x0 = np.array([0.0, 0.0, np.pi - 0.4, 0.5])
    lows, highs = region.boxes()  # dense: a grid on every box, edges included (closed sets)
    k = max(3, int(np.ceil(np.sqrt(4000 / len(lows)))))
    t = np.stack(np.meshgrid(np.linspace(0, 1, k), np.linspace(0, 1, k)), -1).reshape(-1, 2)
    dense = (lows[:, None, :] + t[None] * (highs - lows)[:, None, :]).reshape(-1, 2)
    costs = plan_cost(dense, plan, x0)
    worst_dense = costs.max()
    worst_scenarios = plan_cost(region.scenarios(9), plan, x0).max()
    assert abs(worst_scenarios - worst_dense) <= tolerance * worst_dense
    spread = worst_dense - costs.min()
    assert spread > 0.05 * worst_dense  # the plan's cost does depend on theta


def test_ambiguity_set_api():
    amb = AmbiguitySet(0.9, "eti", n_scenarios=4)
    with pytest.raises(ValueError, match="update"):
        _ = amb.radius
    pts, _, _ = gaussian_cloud(1000, seed=14)
    region = amb.update(pts, np.full(1000, 1e-3))
    assert amb.region is region and amb.accepted and amb.radius == region.diameter / 2
    assert len(amb.scenarios()) == 4
    wide = np.random.default_rng(0).uniform(MODEL.prior_low, MODEL.prior_high, (1000, 2))
    assert amb.update(wide, np.full(1000, 1e-3)) is region and not amb.accepted
    amb.reset()
    assert amb.update(wide, np.full(1000, 1e-3)) is not region


@pytest.mark.parametrize("call,match", [
    (lambda: credible_region(np.zeros((3, 2)), np.ones(3), 1.0), "level"),
    (lambda: credible_region(np.zeros((3, 2)), np.ones(3), 0.9, "box"), "kind"),
    (lambda: credible_region(np.zeros((3, 3)), np.ones(3)), "shape"),
    (lambda: credible_region(np.zeros((3, 2)), -np.ones(3)), "weights"),
    (lambda: credible_region(np.zeros((3, 2)), np.ones(3), 0.9, "hpd", bins=1), "bins"),
    (lambda: BoxRegion([0.2, 0.3], [0.1, 0.4]), "inverted"),
    (lambda: BoxRegion([0.2, np.nan], [0.3, 0.4]), "finite"),
    (lambda: BoxRegion([0.1, 0.2], [0.3, 0.4]).scenarios(0), "positive integer"),
    (lambda: AmbiguitySet(0.9, "box"), "kind"),
    (lambda: AmbiguitySet(0.9, rule="loose"), "rule"),
    (lambda: AmbiguitySet(1.2), "level"),
])
def test_bad_region_input_raises_value_error(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def reference_eti_box(pts, w, level):
    """The ETI box straight from its definition, with full sorts (no tail selection)."""
    depth = np.full(len(pts), np.inf)
    for d in range(2):
        for order in (np.argsort(pts[:, d]), np.argsort(-pts[:, d])):
            depth[order] = np.minimum(depth[order], np.cumsum(w[order]))
    cuts = np.unique(depth)  # the largest trimming whose kept set still holds `level`
    kept = np.array([w[depth >= c].sum() for c in cuts])
    keep = depth >= cuts[kept >= level - 1e-12].max()
    return pts[keep].min(axis=0), pts[keep].max(axis=0)


@pytest.mark.parametrize("seed", range(6))
def test_eti_box_equals_its_definition(seed):
    rng = np.random.default_rng(seed)
    n = [7, 50, 400, 1000, 3000, 1000][seed]
    pts = rng.standard_cauchy((n, 2)) if seed == 5 else rng.normal(size=(n, 2)) @ [[1, 0.5], [0, 1]]
    w = rng.dirichlet(np.ones(n)) if seed % 2 else np.full(n, 1 / n)
    for level in (0.5, 0.9, 0.99):
        low, high = reference_eti_box(pts, w, level)
        region = credible_region(pts, w, level, "eti")
        assert np.array_equal(region.low, low) and np.array_equal(region.high, high)


def test_the_sort_behind_the_equal_tail_box_is_numpy_s_stable_argsort():
    """Ties (and -0.0 against 0.0) keep their index order; both of its paths."""
    from riskmpc.agents.estimation import kernels

    rng = np.random.default_rng(5)
    for trial in range(200):
        n = int(rng.integers(0, 300))
        keys = rng.random(n) if trial % 3 == 0 else rng.integers(0, 1 + trial % 40, n) * 0.5
        if trial % 7 == 0 and n:
            keys[rng.integers(0, n, n // 3)] = -0.0
        for sort in (kernels._merge_argsort, kernels._ascending):
            assert np.array_equal(sort(keys), np.argsort(keys, kind="stable"))
