"""The follower core's control part in one compiled call: from the kinematics to the command.

``control_step`` is what ``FollowerCore._step`` does once the readings are checked and the
operator's input has become state-machine events: the user's twist (the teleoperation tracker's
law, or the cooperative modes' admittance twist handed in), the adaptive sclera force law on x
and y of the body frame where it runs, the re-anchoring of the tracker's target on the axes it
took, and the QP's build, solve and shaping, or nothing when nothing is asked and the joints are
at rest. It calls the kernels each part already has (``tracker_twist``, ``adaptive_step``,
``reanchor``, ``qp_step``) in the reference's order, on the state arrays those parts own; the
reference is ``FollowerCore(..., reference=True)``, whose Python the tests compare this with.
"""

from __future__ import annotations

from common.kernel_cache import njit
from follower.adaptive_compiled import ACTIVE, adaptive_step
from follower.qp.compiled import qp_step
from follower.teleoperation_compiled import reanchor, tracker_twist

N = 5
# ``info``: whether the law ran, its activations before and after (x, y), whether the QP ran, and its outcome
RAN, WAS_X, WAS_Y, NOW_X, NOW_Y, QP_RAN, QP_CODE, QP_MASK, QP_ITERATIONS = range(9)
INFO = 9


@njit(cache=True, nogil=True)
def control_step(tstate, tparams, track, feedforward, v_in, p_tip, R, p_body, J, J_tip, q, q_dot_measured, moving,
                 astate, aparams, aout, run_adaptive, t, fx, fy, depth, length, following, engaged_or_held,
                 reanchor_ok, brake_ok, P, S, L, x, qstate, work, index, q_dot, result, v_user, v_des,
                 info):  # fmt: skip
    """The user's twist into ``v_user`` (the tracker's if ``track``, else ``v_in``), the desired one
    into ``v_des``, the adaptive law if ``run_adaptive`` (its output in ``aout``), and the QP if a
    motion is asked or, with ``brake_ok``, a joint still moves faster than ``moving`` (its command in
    ``q_dot``); ``info`` (layout above) says what ran."""
    for i in range(INFO):
        info[i] = 0
    if track:
        tracker_twist(tstate, p_tip, R, p_body, feedforward, tparams, v_user)
    else:
        for i in range(6):
            v_user[i] = v_in[i]
    for i in range(6):
        v_des[i] = v_user[i]
    if run_adaptive:
        # the lateral velocity of the shaft where it meets the sclera: v + w x (0, 0, -c) in {B}
        c = length - min(max(depth, 0.0), length)
        vx, vy, wx, wy = v_user[0], v_user[1], v_user[3], v_user[4]
        info[RAN] = 1
        info[WAS_X], info[WAS_Y] = astate[ACTIVE] != 0.0, astate[ACTIVE + 1] != 0.0
        adaptive_step(astate, aparams, t, fx, fy, vx - c * wy, vy + c * wx, following, engaged_or_held, aout)
        on_x, on_y = aout[0] != 0.0, aout[1] != 0.0
        info[NOW_X], info[NOW_Y] = on_x, on_y
        if on_x:
            v_des[0] = aout[2] + c * wy
        if on_y:
            v_des[1] = aout[3] - c * wx
        if (on_x or on_y) and reanchor_ok:
            reanchor(tstate, p_tip, R, on_x, on_y)
    asked = False
    for i in range(6):
        asked = asked or v_des[i] != 0.0  # (NaN too)
    braking = False
    if not asked and brake_ok:
        for j in range(N):
            braking = braking or abs(q_dot_measured[j]) > moving[j]
    if asked or braking:
        code, mask, iterations = qp_step(J, J_tip, R, q, v_des, q_dot_measured, True, P, S, L, x, qstate, work,
                                         index, q_dot, result)  # fmt: skip
        info[QP_RAN], info[QP_CODE], info[QP_MASK], info[QP_ITERATIONS] = 1, code, mask, iterations
