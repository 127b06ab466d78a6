"""A follower process's lockstep period in one compiled call: the messages in, agents/driver.py's tick, the answer out.

In lockstep (agents/runtime.py) a follower's period k, once its sensors and its G^f neighbours' estimates of
step k are in, is always the same: read and check them; the driver's tick from ``sense`` (its step-k message
went out ahead, after step k - 1's setpoint); ``exchange``, ``command``; the setpoint, its status and, with the
look-ahead, the message of step k + 1 framed. :func:`lockstep_period` is that, calling the kernels the
Follower's own methods call (agents/follower.py's :func:`sense_step`, :func:`command_step`,
:func:`prepare_step`; agents/consensus.py's :func:`exchange_step`) in the driver's order, and protocol.wire_kernels'
readers and writers: one call from Python instead of ~40, whose cost after every wake-up was the follower's
CPU above its transport floor (docs/performance.md).

Anything it does not take (a message its readers do not accept, a period that is not the steady one: step 0,
no message sent ahead) it leaves untouched for the Python path (the driver and the link's readers, which
accept it or name the refusal): so every refusal keeps its reason and its count, and the state is the
Follower's either way.
"""

from __future__ import annotations

import numpy as np

from agents.consensus import exchange_step
from agents.follower import (FIRST_REJECTED, O_E_D, O_E_V, O_RHO_D, O_RHO_V, O_VCOL, command_step, prepare_step,
                             sense_step)
from agents.jit import kernel
from protocol import wire, wire_kernels

__all__ = ["lockstep_period", "DONE", "NOT_SENSORS", "NOT_ESTIMATES", "NOT_PREPARED", "UNFRAMED", "FIRST_SENSE",
           "FIRST_LEADERS", "ANSWER_FIELDS", "answer_fields", "LockstepPeriod"]

DONE, NOT_SENSORS, NOT_ESTIMATES, NOT_PREPARED, UNFRAMED, FIRST_SENSE, FIRST_LEADERS = range(7)
""":func:`lockstep_period`'s outcome: the answer is framed; the sensors, or an estimate, are not accepted here,
or step k's message did not go out ahead (nothing done: the Python path decides); the command is made but
the setpoint kernel would not frame it (the link's Python writer decides); the first own or leader
observation is not finite (the follower cannot go on, as Follower.sense and prepare raise)."""

ANSWER_FIELDS = ("seq", "system", "component", "target", "follower", "degree")
"""The setpoint endpoint's and the messages' integers, in the order :func:`lockstep_period`'s ``fields`` holds them."""

_read_sensors = kernel(wire_kernels.read_sensors)
_read_estimate = kernel(wire_kernels.read_estimate)
_encode_setpoint = kernel(wire_kernels.encode_setpoint)
_encode_status = kernel(wire_kernels.encode_status)
_encode_estimate = kernel(wire_kernels.encode_estimate)


def answer_fields(*, seq: int, system: int, component: int, target: int, follower: int, degree: int) -> np.ndarray:
    """:data:`ANSWER_FIELDS` as :func:`lockstep_period` takes them."""
    return np.array([seq, system, component, target, follower, degree], dtype=np.int64)


@kernel
def lockstep_period(sensors, due, sensors_spec, sensors_bounds, rows, estimates, estimate_specs, box, nb_estimate,
                    nb_drift, nb_degree, tick, estimator, edges, cgains, layer, sensed, out, kind, td_gains, cf_gains,
                    x1, x2, h, drift_decay, fields, answer_spec, status_spec, estimate_spec, frame):
    """Period ``due`` of a follower from its SENSORS ``sensors`` and its neighbours' ESTIMATEs of the step, back to
    back in ``estimates`` (neighbour order); returns (outcome, setpoint end, status end, estimate end) in ``frame``.

    Readers: protocol.wire_kernels.read_sensors (``sensors_spec``, ``sensors_bounds``, scratch ``rows``) and
    read_estimate (row r of ``estimate_specs`` for neighbour r; ``box``) into ``nb_*`` (the Follower's
    ``received``). The Follower's records: ``tick``, ``estimator``, ``edges``, ``cgains``, ``layer``, ``sensed``,
    ``out`` and its leader filter (``kind``, ``td_gains``, ``cf_gains``, ``x1``, ``x2``), ``h``, ``drift_decay``.
    Writers: the setpoint (``fields``: :data:`ANSWER_FIELDS`; ``answer_spec``), the STATUS (``status_spec``)
    and, with the look-ahead, step k + 1's ESTIMATE (``estimate_spec``, exchange 0) in ``frame``, one after
    the other. Outcomes other than DONE: see :data:`DONE`.
    """
    no = (NOT_SENSORS, 0, 0, 0)
    ahead, n_det, n_lp, n_lv, n_lp1, n_lv1, t, t1 = _read_sensors(sensors, due, sensors_spec, sensors_bounds, rows)
    if ahead < 0:
        return no
    if tick[0].prepared != due:
        return (NOT_PREPARED, 0, 0, 0)
    deg = nb_degree.shape[0]
    size = estimate_spec[0]
    if len(estimates) != deg * size:
        return (NOT_ESTIMATES, 0, 0, 0)
    for r in range(deg):
        if not _read_estimate(estimates[r * size:(r + 1) * size], due * estimate_specs[r, 5], estimate_specs[r], box,
                              nb_estimate, nb_drift, nb_degree, r):
            return (NOT_ESTIMATES, 0, 0, 0)
    # the driver's tick (agents/driver.py): sense; exchange; command; the setpoint and status; the next message
    b1 = 2 + n_det
    if sense_step(due, t, rows[0], rows[1], rows[2:b1], tick, sensed) == FIRST_REJECTED:
        return (FIRST_SENSE, 0, 0, 0)
    exchange_step(tick[0].t_cyber, estimator, nb_estimate, nb_drift, nb_degree, edges, cgains)
    command_step(tick, estimator, layer, sensed, out)
    end = _encode_setpoint(out[0:3], wire_kernels.boot_ms(t), fields[0], fields[1], fields[2], fields[3], answer_spec,
                           frame)
    if end == 0:
        return (UNFRAMED, 0, 0, 0)
    s, e, st = tick[0], estimator[0], layer[0].state
    floats = np.empty(17)
    for m in range(3):
        floats[m] = s.status_pd[m]
        floats[3 + m] = s.status_z[m]
        floats[10 + m] = out[m]
        floats[13 + m] = out[O_VCOL + m]
    floats[6], floats[7], floats[8], floats[9] = out[O_E_D], out[O_RHO_D], out[O_E_V], out[O_RHO_V]
    floats[16] = e.last_ratio_max
    counters = np.empty(6, dtype=np.int64)  # protocol.wire.COUNTER_FIELDS' order
    counters[0], counters[1], counters[2] = st.distance_breaches, st.velocity_breaches, e.breaches
    counters[3], counters[4], counters[5] = st.contacts, st.nonfinite_commands, s.rejected
    ratios = np.empty(3)  # RATIO_FIELDS'
    ratios[0], ratios[1], ratios[2] = e.worst_ratio, st.peak_d, st.peak_v
    status_end = _encode_status(fields[4], due, floats, counters, ratios, status_spec, frame, end)
    if status_end < 0:
        return (UNFRAMED, 0, 0, 0)
    if not ahead or due >= sensors_spec[9]:
        return (DONE, end, status_end, status_end)
    b3 = b1 + n_lp + n_lv
    b4 = b3 + n_lp1
    if prepare_step(due + 1, t1, rows[b3:b4], rows[b4:b4 + n_lv1], tick, estimator, kind, td_gains, cf_gains, x1, x2,
                    h, drift_decay) == FIRST_REJECTED:
        return (FIRST_LEADERS, end, status_end, status_end)
    estimate_end = _encode_estimate(fields[4], due + 1, fields[5], s.pd_k, e.drift, estimate_spec, frame, status_end)
    return (DONE, end, status_end, estimate_end)


class LockstepPeriod:
    """:func:`lockstep_period` for follower ``i``'s controller ``ctrl`` (an agents.follower.Follower) under the
    wire's ``limits``, its setpoints framed as endpoint ``ep`` (unsigned): the arguments built once, none of
    them copied (the kernel advances the controller's own state)."""

    def __init__(self, ctrl, limits, i: int, ep):
        spec, bounds, rows = wire.sensors_spec(limits, i)
        est = ctrl.estimator
        nb_est, nb_drift, nb_deg = ctrl.received
        mav = ep.mav
        self.prepared = ctrl._prepared
        """The step the controller prepared last ((1,): a view of its record)."""
        self.fields = answer_fields(seq=mav.seq, system=mav.srcSystem, component=mav.srcComponent,
                                    target=wire.vehicle_system_id(i), follower=i, degree=len(est.neighbors))
        self.frame = np.zeros(512, dtype=np.uint8)
        especs = np.array([wire.estimate_spec(limits, j) for j in est.neighbors], dtype=np.int64).reshape(-1, 10)
        # the arguments around the estimates and the arrays the Follower may replace (its last good sample's, when
        # detections outgrow it; its filter's, sized at step 0 by the leaders it saw): those are read at each call
        self._ctrl = ctrl
        self.head = (spec, bounds, np.empty((rows, 3)))
        self.records = (especs, float(limits.position_m), nb_est, nb_drift, nb_deg, ctrl._tick, est.state, est._edges,
                        est.gains, ctrl._layer)
        self.filter = (ctrl._kind, ctrl._td_gains, ctrl._cf_gains)
        self.tail = (est._h, est._drift_decay, self.fields, wire.answer_spec(), wire.status_spec(),
                       wire.estimate_spec(limits, i), self.frame)
        self.sensed_capacity = len(ctrl._sensed) >= 2 + limits.followers + limits.leaders - 1  # every detection fits
        # JIT-compiled (no module built ahead of time), the kernel compiles at its first call: here, at start-up,
        # not in step 1 (it refuses b"" untouched)
        self.period(b"", -1, b"")

    def period(self, sensors: bytes, due: int, estimates: bytes) -> tuple:
        """:func:`lockstep_period` of step ``due``'s SENSORS and its neighbours' ESTIMATEs joined (neighbour order);
        its answer is in :attr:`frame`."""
        c = self._ctrl
        return lockstep_period(sensors, due, *self.head, estimates, *self.records, c._sensed, c._out, *self.filter,
                               c._x1, c._x2, *self.tail)
