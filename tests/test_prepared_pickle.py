"""The gain worker's answer through pickle (issue 14 item 5): the derived arrays are rebuilt, not sent."""

from __future__ import annotations

import pickle

import numpy as np

from purpose_control.evaluation import quintic_reference
from purpose_control.tracker import Mode, Tracker, TrackerOptions, prepare


def test_a_prepared_trajectory_survives_pickle_smaller_and_tracks_identically() -> None:
    opts = TrackerOptions(payload_kg=6.0, command_delay_ticks=1)  # a_d / b_d in use
    prepared = prepare(quintic_reference(np.array([0.2, 0.3, 0.3]), 0.6, 6.0), opts, traj_id=7)
    blob = pickle.dumps(prepared, protocol=pickle.HIGHEST_PROTOCOL)
    back = pickle.loads(blob)
    # table, delta and the feedback gains are not in the pickle: 3 arrays of (N + 1) x 9, 9, 18
    n = prepared.gains.n_steps + 1
    derived = (prepared.table.nbytes + prepared.delta.nbytes + prepared.gains.feedback.nbytes)
    assert derived == 8 * n * (9 + 9 + 18)
    everything = sum(a.nbytes for a in (prepared.reference.t_s, prepared.reference.q, prepared.reference.qd,
                                        prepared.reference.qdd, prepared.reference.u_ff, prepared.gains.k_lqr,
                                        prepared.gains.a_d, prepared.gains.b_d)) + derived
    assert len(blob) < everything - 0.9 * derived
    assert back.traj_id == 7 and back.reference.source == prepared.reference.source
    for a, b in ((back.table, prepared.table), (back.delta, prepared.delta),
                 (back.gains.feedback, prepared.gains.feedback), (back.gains.a_d, prepared.gains.a_d),
                 (back.gains.b_d, prepared.gains.b_d), (back.gains.x_hold, prepared.gains.x_hold)):
        assert np.array_equal(a, b)
    assert back.table.flags.c_contiguous and back.gains.feedback.flags.c_contiguous
    assert back.gains.compute_time_s == prepared.gains.compute_time_s
    # the same commands tick by tick, through the end into holding
    trackers = [Tracker(opts), Tracker(opts)]
    for tr, p in zip(trackers, (prepared, back), strict=True):
        tr.tick(10.0, p.reference.q[0], np.zeros(3))
        tr.activate(p, 10.0)
    rng = np.random.default_rng(3)
    for k in range(1, 700):
        q = prepared.reference.q[min(k, n - 1)] + 1e-3 * rng.standard_normal(3)
        a, b = (tr.tick(10.0 + 1e-3 * k, q, np.zeros(3)) for tr in trackers)
        assert a.tau_nm is not None and b.tau_nm is not None
        assert np.array_equal(a.tau_nm, b.tau_nm)
    assert trackers[1].mode == Mode.HOLDING
