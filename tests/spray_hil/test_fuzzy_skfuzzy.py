"""Cross-check of the hand-written Mamdani law against scikit-fuzzy's control system.

scikit-fuzzy builds the same rule base from its own parts: triangular membership
functions (``trimf``), rules with AND = min, its default min implication and max
aggregation, and its centroid defuzzifier. Both must give the same control surface.

Tolerance. Our inference sums the clipped output sets on 801 points (step h = 1/300)
and takes Σμ·u/Σμ; scikit-fuzzy integrates its sampled aggregate (here 2401 points)
as a piecewise-linear curve. Both are exact where the aggregate's kinks fall on the
samples — at the label centres k/3 every kink does (the clip levels are 0 or 1), so
there the two agree to rounding. Elsewhere each kink inside a sample interval costs
at most h²·|Δslope|/8 = h²·6/8 ≈ 8·10⁻⁶ of area (slopes ±3 of the triangles); with at
most 14 kinks against an aggregate area of at least 1/3·(1/3) the centroid moves by
less than ≈ 1·10⁻³ in the worst case and by ~10⁻⁵ in practice. The lookup table the
controller interpolates at run time is the inference sampled at step 1/60 (then made
odd and symmetric to rounding), so at its nodes it must match as well.
"""

from __future__ import annotations

import numpy as np
import pytest

from spray_hil.fuzzy import CENTRES, GRID_POINTS, LABELS, infer, lookup, rule_output, surface

# scikit-fuzzy 0.5 calls np.maximum with a positional out argument (deprecated in numpy 2),
# thousands of times per grid: its warning is theirs, not ours
pytestmark = pytest.mark.filterwarnings("ignore:Passing more than 2 positional arguments:DeprecationWarning")

skfuzzy = pytest.importorskip("skfuzzy")
control = pytest.importorskip("skfuzzy.control")

AT_CENTRES = 1e-9  # every kink on a sample: rounding only
OFF_CENTRES = 1e-3  # the kink bound of the module docstring


@pytest.fixture(scope="module")
def reference():  # type: ignore[no-untyped-def]
    """scikit-fuzzy's simulation of the documented 49-rule table."""
    inputs = np.linspace(-1.0, 1.0, 601)  # step 1/300: every breakpoint k/3 is a sample
    outputs = np.linspace(-4.0 / 3.0, 4.0 / 3.0, 2401)
    x = control.Antecedent(inputs, "x")
    y = control.Antecedent(inputs, "y")
    u = control.Consequent(outputs, "u", defuzzify_method="centroid")
    for var in (x, y, u):
        for label, c in zip(LABELS, CENTRES):
            var[label] = skfuzzy.trimf(var.universe, [c - 1.0 / 3.0, c, c + 1.0 / 3.0])
    rules = [
        control.Rule(x[LABELS[i]] & y[LABELS[j]], u[LABELS[rule_output(i, j)]]) for i in range(7) for j in range(7)
    ]
    sim = control.ControlSystemSimulation(control.ControlSystem(rules), flush_after_run=1_000_000)

    def f(a: float, b: float) -> float:
        sim.input["x"] = a
        sim.input["y"] = b
        sim.compute()
        return float(sim.output["u"])

    return f


def test_surface_matches_scikit_fuzzy_on_the_centre_grid(reference) -> None:  # type: ignore[no-untyped-def]
    table = surface()
    axis = np.linspace(-1.0, 1.0, 13)  # step 1/6: the label centres and the midpoints between them
    worst = 0.0
    for a in axis:
        for b in axis:
            expected = reference(float(a), float(b))
            worst = max(worst, abs(lookup(table, float(a), float(b)) - expected), abs(infer(float(a), float(b)) - expected))
    assert worst < AT_CENTRES


def test_surface_matches_scikit_fuzzy_between_centres(reference) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(7)
    points = rng.uniform(-1.0, 1.0, size=(40, 2))
    diffs = [abs(infer(float(a), float(b)) - reference(float(a), float(b))) for a, b in points]
    assert max(diffs) < OFF_CENTRES
    # and not trivially: the surface varies by O(1) over these points
    assert np.ptp([infer(float(a), float(b)) for a, b in points]) > 0.5


def test_lookup_nodes_match_scikit_fuzzy(reference) -> None:  # type: ignore[no-untyped-def]
    """The run-time table at nodes off the centres (step 1/60 grid), within the kink bound."""
    table = surface()
    nodes = np.linspace(-1.0, 1.0, GRID_POINTS)
    rng = np.random.default_rng(11)
    for i, j in rng.integers(0, GRID_POINTS, size=(30, 2)):
        a, b = float(nodes[i]), float(nodes[j])
        assert abs(lookup(table, a, b) - reference(a, b)) < OFF_CENTRES, (a, b)
