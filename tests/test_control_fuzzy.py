"""Fuzzy inference (Table 1, Mamdani, centroid) against scikit-fuzzy's membership/defuzzification."""

import numpy as np
import pytest
import skfuzzy as fuzz

from shsts_rt.control.fuzzy import LABELS, RULES, centroid, label_peaks, mamdani, tri_memberships


def _skfuzzy_mamdani(e: float, de: float, out_range: float, n: int) -> float:
    """Independent: skfuzzy.trimf/interp_membership/defuzz with the rules looped over by hand."""
    x_in = np.linspace(-1.0, 1.0, 2001)
    x_out = np.linspace(-out_range, out_range, n)
    pk_in, pk_out = label_peaks(), label_peaks(-out_range, out_range)
    h_in, h_out = pk_in[1] - pk_in[0], pk_out[1] - pk_out[0]
    mf_in = [fuzz.trimf(x_in, [p - h_in, p, p + h_in]) for p in pk_in]
    mf_out = [fuzz.trimf(x_out, [p - h_out, p, p + h_out]) for p in pk_out]
    agg = np.zeros_like(x_out)
    for i, row in enumerate(RULES):
        for j, lbl in enumerate(row):
            w = min(fuzz.interp_membership(x_in, mf_in[i], e), fuzz.interp_membership(x_in, mf_in[j], de))
            agg = np.fmax(agg, np.fmin(w, mf_out[LABELS.index(lbl)]))
    if agg.sum() == 0:
        return 0.0
    return float(fuzz.defuzz(x_out, agg, "centroid"))


GRID = np.linspace(-1.0, 1.0, 9)


@pytest.mark.parametrize("out_range", [0.02, 0.05])
def test_mamdani_matches_skfuzzy_on_a_grid(out_range):
    for e in GRID:
        for de in GRID:
            ours = mamdani(float(e), float(de), out_range, 201)
            ref = _skfuzzy_mamdani(float(e), float(de), out_range, 201)
            assert ours == pytest.approx(ref, abs=1e-9 * out_range + 1e-12), (e, de)


def test_off_grid_points_match_too():
    rng = np.random.default_rng(1)
    for e, de in rng.uniform(-1, 1, size=(25, 2)):
        assert mamdani(e, de, 0.05, 401) == pytest.approx(_skfuzzy_mamdani(e, de, 0.05, 401), abs=1e-9)


def test_rule_table_shape_and_symmetry_points():
    assert len(RULES) == 7 and all(len(r) == 7 for r in RULES)
    assert RULES[3][3] == "ZO" and RULES[0][0] == "NB" and RULES[6][6] == "PB"
    assert mamdani(0.0, 0.0, 0.05) == pytest.approx(0.0, abs=1e-12)
    assert mamdani(1.0, 1.0, 0.05) > 0.03  # PB corner
    assert mamdani(-1.0, -1.0, 0.05) < -0.03


def test_inputs_outside_the_domain_are_clipped():
    assert mamdani(5.0, 0.0, 0.02) == mamdani(1.0, 0.0, 0.02)


def test_memberships_partition_unity():
    x = np.linspace(-1, 1, 101)
    assert np.allclose(tri_memberships(x, label_peaks()).sum(axis=0), 1.0)


def test_centroid_of_a_triangle():
    x = np.linspace(0, 2, 201)
    mu = np.maximum(0, 1 - np.abs(x - 1.0))
    assert centroid(x, mu) == pytest.approx(1.0)
    assert centroid(x, np.zeros_like(x)) == 0.0


@pytest.mark.parametrize("out_range", [0.05, 0.3, 1.0, 2.5])
def test_the_output_domain_only_scales_the_result(out_range):
    # what the coordinator's one inference for its four gains rests on (coupling.FuzzyPiCoordinator.gains)
    rng = np.random.default_rng(7)
    for e, de in rng.uniform(-1.2, 1.2, size=(200, 2)):
        assert mamdani(e, de, out_range) == pytest.approx(
            out_range * mamdani(e, de, 1.0), rel=1e-12, abs=1e-15
        )
