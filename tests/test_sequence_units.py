"""Small parts of the sequence application, each on numbers with a known answer: the GPS gate, the
divergence test, GPS interpolation and cleaning."""

import numpy as np
import pytest

from factors import Calibration
from fusion import FusionError
from fusion.sequence.geodesy import clean_fixes, interpolate_positions
from fusion.sequence import FusionPipeline, PipelineConfig
from fusion.sequence.gate import Divergence, GPSGate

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
    diverged = Divergence.from_config(PipelineConfig(divergence_distance=30.0, divergence_time=10.0))
    assert not diverged(0.0, 31.0)
    assert not diverged(9.9, 50.0)
    assert not diverged(10.5, 20.0)  # back within 30 m: the clock restarts
    assert not diverged(11.0, 35.0)
    assert not diverged(20.9, 35.0)
    assert diverged(21.1, 35.0)
    diverged.reset()  # a rebuilt map: the clock starts again
    assert not diverged(21.2, 35.0)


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
    with pytest.raises(FusionError, match="--damping must be one of 'paper', 'warm', got 'hot'"):
        PipelineConfig(damping="hot")


def test_each_option_is_checked_where_it_is_declared():
    """PipelineConfig checks every option's value, the options an option needs, and which method
    takes which: each a one-line FusionError naming the flag."""
    from fusion import EBA, IBA, UBA

    camera = Calibration(400.0, 400.0, 320.0, 176.0)
    for strategy in (UBA(), IBA()):
        FusionPipeline(camera, strategy, PipelineConfig(final="global", final_weight_scale=10.0))
        FusionPipeline(camera, strategy, PipelineConfig(final="global", gps_bias="markov"))
    with pytest.raises(FusionError, match="--final-weight-scale needs --final global"):
        PipelineConfig(final_weight_scale=10.0)
    with pytest.raises(FusionError, match="--gps-bias markov gives the fusions their GPS target"):
        PipelineConfig(gps_bias="markov", gps_keyframes="window")
    with pytest.raises(FusionError, match="--baseline-gps is an option of the baselines"):
        FusionPipeline(camera, IBA(), PipelineConfig(baseline_gps="markov"))
    with pytest.raises(FusionError, match="--sfm-drift or --gps-model"):
        PipelineConfig(sfm_drift=(0.0, 0.0, 0.0))
    with pytest.raises(FusionError, match="--sfm-drift or --gps-model"):
        PipelineConfig(gps_model=(0.0, 3.2, 1.0))
    with pytest.raises(FusionError, match="--final-weight-scale is an option of uba and iba, not of eba"):
        FusionPipeline(camera, EBA(), PipelineConfig(final="global", final_weight_scale=10.0))
    with pytest.raises(FusionError, match="--damping is an option of the fusion BAs"):
        FusionPipeline(camera, None, PipelineConfig(damping="warm"))
    with pytest.raises(FusionError, match="--gps-bias must be one of 'none', 'markov', got 'random'"):
        PipelineConfig(gps_bias="random")
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(FusionError, match="--final-weight-scale must be"):
            PipelineConfig(final="global", final_weight_scale=bad)
    with pytest.raises(FusionError, match="--k must be >= 2, got 1"):
        PipelineConfig(k=1)
    with pytest.raises(FusionError, match="--k must be an integer"):
        PipelineConfig(k=40.5)
    with pytest.raises(FusionError, match="--lever-arm must be 3 finite numbers"):
        PipelineConfig(lever_arm=(1.0, float("nan"), 0.0))


def test_option_tokens_name_runs_and_labels_both_ways():
    """A run's name and a study label are generated from the options, and a label reads back to
    the same options; a token no option of the method has is refused."""
    from fusion.sequence.config import label_vocabulary

    config = PipelineConfig(weight_scale=0.5, lever_arm=(0.1, -1.0, 2.0), damping="warm", final="global",
                            final_weight_scale=30.0)
    tokens = config.name_tokens()
    assert tokens == ["w0.5", "la0.1_-1_2", "warm", "global", "fw30"]
    roles = {"pipeline", "fusion", "weighted"}
    assert PipelineConfig.from_tokens(tokens, roles, "test") == config
    assert "markov" in label_vocabulary(roles) and "warm" not in label_vocabulary({"baseline"})
    with pytest.raises(FusionError, match=r"unknown option \+warm"):
        PipelineConfig.from_tokens(["warm"], {"baseline"}, "test")
    with pytest.raises(FusionError, match=r"unknown option \+hot"):
        PipelineConfig.from_tokens(["hot"], roles, "test")


