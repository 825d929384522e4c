"""Small parts of the sequence application, each on numbers with a known answer: the GPS gate, the
divergence test, GPS interpolation and cleaning."""

import numpy as np
import pytest

from factors import Calibration
from fusion.sequence.geodesy import clean_fixes, interpolate_positions
from fusion.sequence.pipeline import FusionPipeline, GPSGate, PipelineConfig

GATE = dict(threshold=15.0, interval=1.0, max_age=10.0, patience=5)


def test_gate_believes_the_first_fix_and_a_slowly_moving_offset():
    gate = GPSGate(**GATE)
    assert gate.innovation(0.0, np.array([3.0, 0.0, 0.0])) is None  # no history: believed
    for i in range(1, 20):  # 10 keyframes a second, the offset drifting by 0.1 m a keyframe
        t, offset = 0.1 * i, np.array([3.0 + 0.1 * i, 0.0, 0.0])
        assert gate.innovation(t, offset) is None
        gate.record(t, offset, np.zeros(3))


def test_gate_refuses_a_jump_and_measures_it():
    gate = GPSGate(**GATE)
    for i in range(15):
        gate.record(0.1 * i, np.array([2.0, 1.0, 0.0]), np.zeros(3))
    innovation = gate.innovation(1.5, np.array([22.0, 1.0, 0.0]))
    assert innovation == pytest.approx(20.0, abs=1e-9)


def test_gate_adds_back_what_the_updates_pulled():
    """A fusion that pulls each keyframe by p towards the GPS shrinks the next offset by p: no outlier."""
    gate = GPSGate(**GATE)
    offset = np.array([30.0, 0.0, 0.0])
    for i in range(20):
        assert gate.innovation(0.1 * i, offset) is None, i
        pull = np.array([1.4, 0.0, 0.0])  # 14 m a second towards the GPS
        gate.record(0.1 * i, offset, pull)
        offset = offset - pull


def test_gate_believes_again_after_patience_or_a_long_gap():
    gate = GPSGate(**GATE)
    for i in range(10):
        gate.record(0.1 * i, np.zeros(3), np.zeros(3))
    far = np.array([40.0, 0.0, 0.0])
    results = [gate.innovation(1.0 + 0.1 * i, far) for i in range(GATE["patience"] + 1)]
    assert all(r is not None for r in results[:-1]) and results[-1] is None  # believed after 5 refusals
    gate = GPSGate(**GATE)
    gate.record(0.0, np.zeros(3), np.zeros(3))
    assert gate.innovation(0.5, far) is not None
    assert gate.innovation(10.6, far) is None  # nothing recorded for more than max_age seconds


def test_divergence_needs_distance_for_the_whole_time():
    pipeline = FusionPipeline(Calibration(400.0, 400.0, 320.0, 176.0), None,
                              PipelineConfig(divergence_distance=30.0, divergence_time=10.0))
    assert not pipeline._diverged(0.0, 31.0)
    assert not pipeline._diverged(9.9, 50.0)
    assert not pipeline._diverged(10.5, 20.0)  # back within 30 m: the clock restarts
    assert not pipeline._diverged(11.0, 35.0)
    assert not pipeline._diverged(20.9, 35.0)
    assert pipeline._diverged(21.1, 35.0)


def test_interpolation_is_exact_on_a_straight_motion_and_refuses_gaps_and_the_outside():
    t = np.array([0.0, 1.0, 2.0, 3.0, 10.0, 11.0])
    xyz = np.column_stack([2.0 * t, -t, np.zeros_like(t)])
    query = np.array([-0.5, 0.0, 0.25, 1.5, 3.0, 5.0, 10.5, 11.0, 11.5])
    out = interpolate_positions(t, xyz, query, max_gap=3.0)
    inside = np.array([False, True, True, True, True, False, True, True, False])
    np.testing.assert_allclose(out[inside], np.column_stack([2.0 * query, -query, 0 * query])[inside], atol=1e-12)
    assert np.isnan(out[~inside]).all()  # before, in the 7 s gap, after
    with pytest.raises(ValueError, match="strictly increasing"):
        interpolate_positions(t[::-1], xyz, query)


def test_cleaning_drops_nan_and_duplicates_and_sorts():
    t = np.array([0.0, 2.0, 1.0, 1.0, 3.0, np.nan, 4.0])
    xyz = np.column_stack([t, t, t])
    xyz[4] = np.nan
    xyz[3] = 99.0  # a duplicate time: the first of the two is kept
    cleaned = clean_fixes(t, xyz)
    np.testing.assert_array_equal(cleaned.t, [0.0, 1.0, 2.0, 4.0])
    np.testing.assert_array_equal(cleaned.xyz[:, 0], [0.0, 1.0, 2.0, 4.0])
    assert (cleaned.dropped_nan, cleaned.dropped_duplicate, cleaned.reordered) == (2, 1, True)


def test_warm_damping_starts_from_the_last_accepted_lambda():
    """'warm': the first fusion is the paper's (no previous lambda); later ones start from the last
    accepted lambda of the previous fusion, clamped to [1e-6, 1e2]."""
    from fusion import EBA

    pipeline = FusionPipeline(Calibration(400.0, 400.0, 320.0, 176.0), EBA(), PipelineConfig(damping="warm"))
    assert pipeline._strategy() == EBA()
    pipeline._lambda = 1e-9
    assert pipeline._strategy().lambda_init == 1e-6
    pipeline._lambda = 1e-4
    assert pipeline._strategy() == EBA(lambda_init=1e-4)
    paper = FusionPipeline(Calibration(400.0, 400.0, 320.0, 176.0), EBA(), PipelineConfig())
    paper._lambda = 1e-4
    assert paper._strategy() == EBA()
    with pytest.raises(Exception, match="damping must be"):
        FusionPipeline(Calibration(400.0, 400.0, 320.0, 176.0), EBA(), PipelineConfig(damping="hot"))


def test_gps_bias_markov_is_for_the_global_pass_of_uba_and_iba():
    """'markov' weights the GPS term of the global pass (many GPS keys in time); anywhere else it
    would change nothing, so it is refused with a one-line error."""
    from fusion import EBA, IBA
    from fusion.errors import FusionError

    camera = Calibration(400.0, 400.0, 320.0, 176.0)
    FusionPipeline(camera, IBA(), PipelineConfig(final="global", gps_bias="markov"))
    for strategy, config in ((IBA(), PipelineConfig(gps_bias="markov")),
                             (EBA(), PipelineConfig(final="global", gps_bias="markov"))):
        with pytest.raises(FusionError, match="gps_bias 'markov'"):
            FusionPipeline(camera, strategy, config)
    with pytest.raises(FusionError, match="gps_bias must be"):
        FusionPipeline(camera, IBA(), PipelineConfig(final="global", gps_bias="random"))
    with pytest.raises(FusionError, match="gps_bias_tau must be > 0"):
        FusionPipeline(camera, IBA(), PipelineConfig(final="global", gps_bias="markov", gps_bias_tau=0.0))


def test_final_weight_scale_is_for_the_global_pass_of_uba_and_iba():
    """The global pass's weight scale changes nothing elsewhere: refused with a one-line error."""
    from fusion import EBA, IBA, UBA
    from fusion.errors import FusionError

    camera = Calibration(400.0, 400.0, 320.0, 176.0)
    for strategy in (UBA(), IBA()):
        FusionPipeline(camera, strategy, PipelineConfig(final="global", final_weight_scale=10.0))
    for strategy, config in ((IBA(), PipelineConfig(final_weight_scale=10.0)),
                             (EBA(), PipelineConfig(final="global", final_weight_scale=10.0))):
        with pytest.raises(FusionError, match="final_weight_scale scales the weight of the global pass"):
            FusionPipeline(camera, strategy, config)
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(FusionError, match="final_weight_scale must be a positive number"):
            FusionPipeline(camera, IBA(), PipelineConfig(final="global", final_weight_scale=bad))
