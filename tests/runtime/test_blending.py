"""AgeEnsemble, CrossFade and StateLookahead: the command each step, against oracles."""

from __future__ import annotations

import numpy as np
import pytest
from runtime_helpers import StampPolicy

from edgec.errors import RuntimeConfigError
from edgec.runtime import (
    TEDA,
    AgeEnsemble,
    ControlLoop,
    CrossFade,
    LoopConfig,
    NaiveAsync,
    Policy,
    Prediction,
    Scripted,
    StateLookahead,
    VirtualClock,
    lookahead_state,
)

NO_SAFE = LoopConfig(inference_timeout_s=1e9, safe_action=lambda step, last, robot: None)
PERIOD = 0.02


def simulate(scheduler, k=12, steps=60, latencies=(0.05,), dim=2, seed=0, policy=None):
    scripted = Scripted(latencies[-1], dict(enumerate(latencies)))
    clock = VirtualClock(predict_s=lambda i, rng, p: scripted(i, rng, p), execute_s=PERIOD)
    return ControlLoop(policy or StampPolicy(k, dim, seed), scheduler, clock, config=NO_SAFE).run(steps)


def covering(report, t, lookahead=0):
    """(serving stamp, last step, action) of every chunk that had arrived and covers step t."""
    s = report.steps[t]
    out = []
    for p in report.predictions:
        if p.actions is None or p.finished_s is None or p.finished_s > s.start_s or p.outcome != "used":
            continue
        stamp = p.stamp if p.warmup else p.stamp + lookahead
        if stamp <= t < stamp + len(p.actions):
            out.append((stamp, stamp + len(p.actions) - 1, p.actions[t - stamp]))
    return out


LATENCIES = [(0.05,), (0.011, 0.13, 0.03, 0.07, 0.2, 0.01), (0.09,)]


@pytest.mark.parametrize("latencies", LATENCIES)
@pytest.mark.parametrize(("m", "fade_out"), [(0.1, 0), (1.0, 4), (-0.3, 2), (0.0, 0)])
def test_age_ensemble_is_the_age_weighted_mean_of_the_arrived_covering_chunks(latencies, m, fade_out):
    report = simulate(AgeEnsemble(m=m, fade_out=fade_out), latencies=latencies)
    for t, got in enumerate(report.actions):
        live = covering(report, t)
        if not live:
            assert report.steps[t].underrun and np.isnan(got).all()
            continue
        stamps = np.array([c[0] for c in live], float)
        w = np.exp(-m * (stamps - stamps.max()))
        w *= np.minimum(1.0, np.array([c[1] - t + 1 for c in live]) / (fade_out + 1))
        want = (w[:, None] * np.array([c[2] for c in live])).sum(0) / w.sum()
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12, err_msg=f"step {t}")
        assert report.steps[t].ensemble_size == len(live)


def test_age_ensemble_equals_teda_when_a_chunk_comes_every_step():
    # consecutive stamps: the age in steps is the arrival index, so the weights agree
    for m in (0.1, 1.0):
        a = simulate(AgeEnsemble(m=m), latencies=(0.015,))
        b = simulate(TEDA(m=m), latencies=(0.015,))
        np.testing.assert_allclose(a.actions, b.actions, rtol=1e-9, atol=1e-12)


def test_fade_out_takes_an_ending_chunk_out_gradually():
    from edgec.runtime import Chunk

    def commands(fade_out):
        sched = AgeEnsemble(m=0.0, fade_out=fade_out)
        sched.on_chunk(Chunk(0, np.zeros((10, 1)), warmup=True), 0)
        out = []
        for t in range(12):
            if t == 4:
                sched.on_chunk(Chunk(4, np.ones((10, 1))), 4)
            out.append(sched.action(t).action[0])
            sched.end_step(t)
        return np.array(out)

    hard, soft = commands(0), commands(4)
    np.testing.assert_allclose(hard[4:], [0.5] * 6 + [1.0] * 2)
    np.testing.assert_allclose(soft[6:10], [1 / (1 + r) for r in (4 / 5, 3 / 5, 2 / 5, 1 / 5)])
    assert np.abs(np.diff(soft[5:])).max() < 0.2 < np.abs(np.diff(hard[5:])).max()


@pytest.mark.parametrize("window", [1, 3, 6])
def test_cross_fade_blends_the_new_chunk_in_linearly(window):
    report = simulate(CrossFade(window=window), latencies=(0.05, 0.03, 0.09, 0.05))
    plan: dict[int, np.ndarray] = {}  # the oracle replays the arrivals in order
    chunks = sorted((p for p in report.predictions if p.outcome == "used"), key=lambda p: p.stamp)
    by_step: dict[int, list] = {}
    for p in chunks:
        by_step.setdefault(p.arrival_step, []).append(p)
    for t, got in enumerate(report.actions):
        for p in by_step.get(t, []):
            first = max(t, p.stamp)
            for s in range(first, p.stamp + len(p.actions)):
                alpha = min(1.0, (s - first + 1) / window)
                new = p.actions[s - p.stamp]
                plan[s] = new if s not in plan else (1 - alpha) * plan[s] + alpha * new
        if t not in plan:
            assert report.steps[t].underrun
            continue
        np.testing.assert_allclose(got, plan[t], rtol=1e-9, atol=1e-12, err_msg=f"step {t}")


def test_cross_fade_of_one_step_is_naive_async():
    a = simulate(CrossFade(window=1), latencies=(0.05, 0.11, 0.03))
    b = simulate(NaiveAsync(), latencies=(0.05, 0.11, 0.03))
    np.testing.assert_allclose(a.actions, b.actions)


@pytest.mark.parametrize("scheduler", [AgeEnsemble(m=0.2, lookahead=3), CrossFade(window=2, lookahead=3)])
def test_lookahead_reads_a_chunk_as_planned_from_stamp_plus_l(scheduler):
    # latency 0.05 s: each prediction arrives 3 steps after its observation, so nothing is stale
    report = simulate(scheduler, latencies=(0.05,))
    used = [p for p in report.predictions if p.outcome == "used" and not p.warmup]
    assert used and all(p.dropped == 0 and p.arrival_step - p.stamp == 3 for p in used)
    if isinstance(scheduler, AgeEnsemble):
        for t in range(len(report.actions)):
            live = covering(report, t, lookahead=3)
            assert report.steps[t].ensemble_size == len(live)


def test_lookahead_drops_what_arrives_later_than_l():
    report = simulate(AgeEnsemble(lookahead=2), latencies=(0.05,))  # arrives 3 steps later: 1 stale
    used = [p for p in report.predictions if p.outcome == "used" and not p.warmup]
    assert used and all(p.dropped == 1 for p in used)


def test_refuses_chunks_no_longer_than_the_delay():
    with pytest.raises(RuntimeConfigError, match="k > D"):
        AgeEnsemble(lookahead=12).check(12, None)
    with pytest.raises(RuntimeConfigError, match="k > D"):
        CrossFade().check(6, 6)
    for bad in (lambda: AgeEnsemble(fade_out=-1), lambda: CrossFade(window=0), lambda: AgeEnsemble(lookahead=-1)):
        with pytest.raises(RuntimeConfigError):
            bad()


def test_lookahead_state_moves_the_state_by_the_planned_motion():
    state = np.array([1.0, 2.0], np.float32)
    plan = np.array([[0.0, 0.0], [0.5, 1.0], [1.0, 3.0]])
    np.testing.assert_allclose(lookahead_state(state, plan, 2), [2.0, 5.0])
    np.testing.assert_allclose(lookahead_state(state, plan, 1, mode="target"), [0.5, 1.0])
    assert lookahead_state(state, plan, 2).dtype == np.float32
    for plan_, d in ((None, 2), (plan, 3), (plan, 0), (plan, None)):  # no plan that far: unchanged
        np.testing.assert_array_equal(lookahead_state(state, plan_, d), state)
    with pytest.raises(RuntimeConfigError):
        lookahead_state(state, plan, 1, mode="other")


def test_state_lookahead_feeds_the_policy_the_state_at_the_chunk_start():
    seen = []

    class Recorder(Policy):
        def predict(self, obs, context):
            seen.append((context, np.array(obs["qpos"])))
            return Prediction(np.arange(12, dtype=float)[:, None] + 100.0 * context.stamp)

    class Robot:
        def observe(self):
            return {"qpos": np.full(1, 7.0)}

        def act(self, action):
            pass

    clock = VirtualClock(predict_s=0.05, execute_s=PERIOD)
    report = ControlLoop(StateLookahead(Recorder()), AgeEnsemble(m=0.0, lookahead=3), clock, Robot(), NO_SAFE).run(30)
    assert seen[0][1][0] == 7.0  # the first prediction: no plan yet, the state as measured
    assert len(seen) > 3
    for context, qpos in seen[1:]:
        assert context.delay == 3 and len(context.leftover) > 3
        assert qpos[0] == pytest.approx(7.0 + context.leftover[3][0] - context.leftover[0][0])
    assert not any(p.dropped for p in report.predictions)


def test_smooth_turns_a_plan_step_into_a_centred_ramp():
    from edgec.runtime import Chunk

    sched = AgeEnsemble(m=0.0, smooth=2)
    sched.on_chunk(Chunk(0, np.r_[np.zeros(6), np.ones(14)][:, None], warmup=True), 0)
    out = []
    for t in range(12):
        out.append(sched.action(t).action[0])
        sched.end_step(t)
    # the plan steps from 0 to 1 at step 6; a box of 5 steps centred on each step, nothing delayed
    np.testing.assert_allclose(out[:10], [0, 0, 0, 0, 0.2, 0.4, 0.6, 0.8, 1.0, 1.0])
    plain = AgeEnsemble(m=0.3)
    assert plain.smooth == 0


@pytest.mark.parametrize("latencies", LATENCIES)
def test_smooth_is_the_box_mean_of_the_unsmoothed_commands_when_the_plan_holds(latencies):
    # chunks that agree (one global trajectory): the plan never changes, so the window is the raw commands'
    class Global(Policy):
        def predict(self, obs, context):
            return Prediction(np.sin(0.3 * (context.stamp + np.arange(12)))[:, None])

    raw = simulate(AgeEnsemble(m=0.2), policy=Global(), latencies=latencies)
    smooth = simulate(AgeEnsemble(m=0.2, smooth=2), policy=Global(), latencies=latencies)
    a, b = raw.actions[:, 0], smooth.actions[:, 0]
    for t in range(2, len(a) - 2):
        if np.isfinite(a[t - 2 : t + 3]).all():
            assert b[t] == pytest.approx(a[t - 2 : t + 3].mean(), abs=1e-9)
