"""Flexible power train (FP), Froberg & Nielsen 2008 Sec. IV-A, eqs. (31)-(36), as one definition.

States x = (v, omega_e, theta_d, p_i): vehicle speed, engine speed, driveshaft twist (wheel
side) and intake manifold pressure. Inputs u = (A_eff, brake_force, drive_ratio), the last one
gearbox times final drive, 0 in neutral. Output y = v.

Vehicle, engine, gearbox and road load are those of SP (:mod:`invdyn.sp`, called, not
copied); FP adds a torsionally flexible driveshaft, stiffness k and damping c, between the
gearbox output and the wheels. With i = drive_ratio, r = wheel radius, eta = driveline
efficiency, m_w = vehicle mass + wheel inertia / r^2:

clutch locked (in gear), :func:`rhs_locked`::

    theta_d' = omega_e / i - v / r
    T_s      = k theta_d + c theta_d'                     shaft torque at the wheels
    v'       = (T_s / r - F_road(v) - F_b) / m_w
    omega_e' = (T_e(omega_e, p_i) - T_s / (i eta)) / J_e
    p_i'     = manifold pressure rate(omega_e, p_i, A_eff)

clutch slipping or open, :func:`rhs_slipping` (the engine held at idle speed omega_idle by
the idle controller and the driver's clutch, omega_e' = 0; the gearbox side is massless so
the clutch passes the engine torque)::

    T_s      = i eta T_e(omega_idle, p_i)                 0 in neutral: the twist relaxes
    theta_d' = (T_s - k theta_d) / c
    v'       = (T_s / r - F_road(v) - F_b) / m_w
    p_i'     = manifold pressure rate(omega_idle, p_i, A_eff)

Both are affine in A_eff and brake_force and use only ``ops`` and arithmetic, so the inversion
engine evaluates them with sympy. The clutch rules shared by the forward stepper
(:mod:`invdyn.fp_forward`) and the inverse are :func:`change_gear` (gear changes),
:func:`clutch_output_speed` with :func:`lock_up` (a slipping clutch locks where its output
speed rises to idle) and :func:`slip_margin` with :func:`slip` (a locked clutch slips where
the wheel-side engine speed i v / r falls to ``clutch_slip_speed_ratio`` times idle: the driver's clutch and the
idle controller keep the engine from stalling, so a crawl after a locked phase is driven as a
launch is, not with the engine dragged below idle).
The dry-friction brake at standstill is :func:`acceleration`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import sp
from .modeldef import CLUTCH_STATES, DrivelineState, HybridRules, Mode, ModelDefinition, Signal, param_field
from .modeldef import change_gear as change_gear_compiled
from .ops import NUMERIC
from .sp import SPParams


@dataclass(frozen=True)
class FPParams(SPParams):
    """Parameters of the flexible power train: :class:`~invdyn.sp.SPParams` plus the driveshaft.

    A subclass: every SP field keeps its default, unit and range, and SP's ``__post_init__``
    validates the two new fields from their metadata as well. The driveshaft values are a
    lumped wheel-side torsional compliance (both half shafts, the clutch damper springs and
    the tyre carcass reflected to the wheels). Linearised about steady speed with the clutch
    locked, the first driveline ("shuffle") mode is at 2.0 Hz in 1st gear (damping ratio
    0.17), 4.9 Hz in 3rd (0.37) and 8.1 Hz in 5th (0.59; the engine inertia seen through a
    small ratio is light): a typical passenger car has 2-8 Hz and a lightly damped 1st gear.
    The zero dynamics of the traction inverse have the eigenvalue -k/c = -42 1/s, faster than
    the intake manifold (about -13.5 1/s at 50 km/h in 3rd): the paper's remark that they are
    slower would need c > 270 N m s/rad, which overdamps the shuffle from 3rd gear up.
    """

    driveshaft_stiffness: float = param_field(
        3600.0, "N.m/rad",
        "Torsional stiffness k of both driveshafts together, wheel side, lumping clutch damper and "
        "tyre compliance: shuffle mode 2.0 Hz (1st gear) to 8.1 Hz (5th gear).", 100.0, 1e7)
    driveshaft_damping: float = param_field(
        85.0, "N.m.s/rad",
        "Torsional damping c of the driveshafts, wheel side: shuffle damping ratio 0.17 in 1st gear "
        "(modest, so shuffle shows); zero dynamics eigenvalue -k/c = -42 1/s.", 1.0, 1e5)
    clutch_slip_speed_ratio: float = param_field(
        0.95, "1",
        "A locked clutch starts to slip (the driver's clutch and the idle controller keep the engine from "
        "stalling) where the wheel-side engine speed, drive ratio times v / wheel_radius, falls to this "
        "fraction of idle_speed. Below 1, so that a clutch that has just locked at idle speed does not slip "
        "again at once.", 0.5, 0.999)


# ----------------------------------------------------------------------------- building blocks

def twist_rate_locked(x, drive_ratio, P: FPParams):
    """Driveshaft twist rate with the clutch locked, omega_e / i - v / r (i > 0). [rad/s]"""
    return x["omega_e"] / drive_ratio - x["v"] / P.wheel_radius


def shaft_torque_locked(x, drive_ratio, P: FPParams):
    """Shaft torque at the wheels with the clutch locked, k theta_d + c theta_d'. [N m]"""
    return P.driveshaft_stiffness * x["theta_d"] + P.driveshaft_damping * twist_rate_locked(x, drive_ratio, P)


def shaft_torque_slipping(x, drive_ratio, P: FPParams, ops=NUMERIC):
    """Shaft torque at the wheels with the clutch slipping or open, i eta T_e(omega_idle, p_i). [N m]"""
    return drive_ratio * P.driveline_efficiency * sp.engine_torque(P.idle_speed, x["p_i"], P, ops)


def twist_rate_slipping(x, drive_ratio, P: FPParams, ops=NUMERIC):
    """Driveshaft twist rate with the clutch slipping or open, (T_s - k theta_d) / c. [rad/s]"""
    T_s = shaft_torque_slipping(x, drive_ratio, P, ops)
    return (T_s - P.driveshaft_stiffness * x["theta_d"]) / P.driveshaft_damping


def shaft_torque(x, drive_ratio, clutch: str, P: FPParams):
    """Shaft torque at the wheels in clutch state ``clutch`` (see :data:`CLUTCH_STATES`). [N m]"""
    _check_clutch(clutch)
    return shaft_torque_locked(x, drive_ratio, P) if clutch == "locked" else shaft_torque_slipping(x, drive_ratio, P)


def clutch_output_speed(x, drive_ratio, P: FPParams, ops=NUMERIC):
    """Speed of the clutch's gearbox side while slipping, omega_c = i (theta_d' + v / r). [rad/s]

    The clutch locks when it reaches idle speed (then omega_e = idle = omega_c, continuous).
    """
    return drive_ratio * (twist_rate_slipping(x, drive_ratio, P, ops) + x["v"] / P.wheel_radius)


class _KinkedAbsOps:
    """An ``ops`` backend whose ``abs`` has DiracDelta-free derivatives (sympy backend only).

    The drag term v |v| of :func:`invdyn.sp.road_load` is differentiated three times in
    FP's traction mode (relative degree 3); sympy's d sign(v)/dv = 2 DiracDelta(v) cannot be
    printed as numpy code. Away from v = 0 the derivative of sign is 0, and at v = 0 it only
    ever multiplies v. This backend gives abs -> sign -> 0; every other name is ``base``'s.
    """

    _abs = None

    def __init__(self, base):
        self._base = base

    def __getattr__(self, name):
        return getattr(self._base, name)

    @property
    def abs(self):
        if _KinkedAbsOps._abs is None:
            import sympy

            # named like sympy's classes so that the code printers print them as abs and sign
            class sign(sympy.sign):
                def fdiff(self, argindex=1):
                    return sympy.S.Zero

                def _eval_derivative(self, x):
                    return sympy.S.Zero

            class Abs(sympy.Abs):
                def fdiff(self, argindex=1):
                    return sign(self.args[0])

                def _eval_derivative(self, x):
                    return sympy.Derivative(self.args[0], x, evaluate=True) * sign(self.args[0])

            _KinkedAbsOps._abs = Abs
        return _KinkedAbsOps._abs


def _road_ops(ops):
    return _KinkedAbsOps(ops) if getattr(ops, "name", "") == "symbolic" else ops


def _vehicle_rate(v, T_s, brake_force, road_grade, P, ops):
    road, _ = sp.road_load(v, road_grade, P, _road_ops(ops))
    return (T_s / P.wheel_radius - road - brake_force) / sp.wheel_mass(P)


# ----------------------------------------------------------------------------- model equations
def rhs_locked(x, u, P: FPParams, ops=NUMERIC):
    """dx/dt with the clutch locked (in gear), affine in A_eff and brake_force.

    Returns rates of v [m/s2], omega_e [rad/s2], theta_d [rad/s], p_i [Pa/s]. Valid while
    moving and for drive_ratio > 0; :func:`acceleration` adds the standstill hold.
    """
    v, omega, p, i = x["v"], x["omega_e"], x["p_i"], u["drive_ratio"]
    dtheta = omega / i - v / P.wheel_radius
    T_s = P.driveshaft_stiffness * x["theta_d"] + P.driveshaft_damping * dtheta
    domega = (sp.engine_torque(omega, p, P, ops) - T_s / (i * P.driveline_efficiency)) / P.engine_inertia
    return {"v": _vehicle_rate(v, T_s, u["brake_force"], u.get("road_grade", 0.0), P, ops), "omega_e": domega, "theta_d": dtheta,
            "p_i": sp.manifold_pressure_rate(omega, p, u["A_eff"], P, ops)}


def rhs_slipping(x, u, P: FPParams, ops=NUMERIC):
    """dx/dt with the clutch slipping (i > 0) or open (i = 0), engine held at P.idle_speed.

    omega_e is a held state: its rate is 0 and its value is not used (the equations use
    ``P.idle_speed``). Affine in A_eff and brake_force.
    """
    v, p, i = x["v"], x["p_i"], u["drive_ratio"]
    T_s = i * P.driveline_efficiency * sp.engine_torque(P.idle_speed, p, P, ops)
    dtheta = (T_s - P.driveshaft_stiffness * x["theta_d"]) / P.driveshaft_damping
    return {"v": _vehicle_rate(v, T_s, u["brake_force"], u.get("road_grade", 0.0), P, ops), "omega_e": 0.0 * v, "theta_d": dtheta,
            "p_i": sp.manifold_pressure_rate(P.idle_speed, p, u["A_eff"], P, ops)}


#: The model's default right-hand side (traction and braking in gear).
rhs = rhs_locked

_RHS = {"open": rhs_slipping, "slipping": rhs_slipping, "locked": rhs_locked}


def rhs_for(clutch: str):
    """The right-hand side of clutch state ``clutch``: rhs_locked or rhs_slipping."""
    _check_clutch(clutch)
    return _RHS[clutch]


def output(x, P: FPParams, ops=NUMERIC):
    """y = v. [m/s]"""
    return {"v": x["v"]}


def acceleration(x, u, clutch: str, P: FPParams):
    """dv/dt of the forward model with the dry-friction brake, as :func:`invdyn.sp.acceleration`. [m/s2]

    The brake opposes motion; at standstill (v <= 0) the vehicle is held unless the drive
    force T_s / r - F_road(0) exceeds the brake force, and it never rolls backwards.
    """
    T_s = shaft_torque(x, u["drive_ratio"], clutch, P)
    road, _ = sp.road_load(x["v"], u.get("road_grade", 0.0), P)
    net = T_s / P.wheel_radius - road
    moving = (np.asarray(x["v"]) > 0.0) | (net > u["brake_force"])
    return np.where(moving, (net - u["brake_force"]) / sp.wheel_mass(P), 0.0)


def idle_state(P: FPParams):
    """Idle in neutral at exactly P.idle_speed: (omega_idle [rad/s], p_i [Pa], A_eff [m2]).

    FP's engine is held at ``P.idle_speed`` while the clutch is open or slips, whereas
    :func:`invdyn.sp.idle_state` idles at SP's smooth-maximum engine speed at standstill
    (1.4 % higher); this is the same construction at P.idle_speed, so the idle state is an
    equilibrium of :func:`rhs_slipping` in neutral (zero net torque, stationary p_i).
    """
    omega = float(P.idle_speed)
    p = -sp.engine_torque(omega, 0.0, P) / (sp.engine_torque(omega, 1.0, P) - sp.engine_torque(omega, 0.0, P))
    area = sp.cylinder_air_flow(omega, p, P) / sp.throttle_flow(1.0, p, P)
    if area <= P.throttle_area_min:
        raise ValueError(f"throttle_area_min = {P.throttle_area_min:g} m2 lets more air through than the engine "
                         f"needs at idle ({area:g} m2 holds idle): choose a smaller closed-throttle area")
    return omega, float(p), float(area)


def nominal(P: FPParams):
    """Steady 50 km/h in third gear, clutch locked: the operating point for beta and the linearisation.

    theta_d' = 0, so omega_e = i v / r; the shaft carries the road load, T_s = r F_road =
    k theta_d, and the engine delivers T_s / (i eta).
    """
    v, ratio = 50.0 / 3.6, float(sp.total_ratio(3, P))
    omega = ratio * v / P.wheel_radius
    T_s = P.wheel_radius * float(sp.road_load(v, 0.0, P)[0])
    T_e = T_s / (ratio * P.driveline_efficiency)
    c0 = float(sp.engine_torque(omega, 0.0, P))
    c1 = float(sp.engine_torque(omega, 1.0, P)) - c0
    p = (T_e - c0) / c1
    area = sp.cylinder_air_flow(omega, p, P) / sp.throttle_flow(1.0, p, P)
    x = {"v": v, "omega_e": float(omega), "theta_d": T_s / P.driveshaft_stiffness, "p_i": float(p)}
    return x, {"A_eff": float(area), "brake_force": 0.0, "drive_ratio": ratio, "road_grade": 0.0}


# ----------------------------------------------------------------------------- clutch rules
def _check_clutch(clutch):
    if clutch not in _RHS:
        raise ValueError(f"clutch state {clutch!r} is not one of {CLUTCH_STATES}")


def lock_up(x, P: FPParams, ops=NUMERIC) -> dict:
    """The state at the lock-up event while slipping: omega_e = idle (= omega_c there)."""
    return {**x, "omega_e": P.idle_speed + 0.0 * x["omega_e"]}


def slip_margin(x, drive_ratio, P: FPParams):
    """Slip speed minus the wheel-side engine speed i v / r with the clutch locked: the clutch
    slips where it rises through 0, at ``clutch_slip_speed_ratio`` times idle (the lock-up is at
    idle). The wheel side, not the engine: the engine speed swings with the driveshaft's shuffle
    (5-6 % of idle in first gear at a crawl), more than the 5 % between lock and slip, and a
    driver does not declutch on a swing; measured on the engine speed, those swings made the
    clutch lock, slip and lock again within 0.1 s. [rad/s]"""
    return P.clutch_slip_speed_ratio * P.idle_speed - drive_ratio * x["v"] / P.wheel_radius


def slip(x, P: FPParams, ops=NUMERIC) -> dict:
    """The state where the locked clutch starts to slip: the idle controller takes the engine
    to idle (omega_e := idle, a held state while slipping); v, theta_d and p_i go on."""
    return {**x, "omega_e": P.idle_speed + 0.0 * x["omega_e"]}


def change_gear(x, clutch: str, ratio_old: float, ratio_new: float, P: FPParams):
    """Apply a gear change (total ratios, 0 = neutral) to the state and the clutch state.

    The rules, shared by the forward stepper and the inverse, written once as compiled code
    (:func:`change_gear_rule`; this is its wrapper for dicts):

    * to neutral (``ratio_new == 0``): clutch open, omega_e := idle (a documented reset: the
      idle controller is ideal);
    * locked, g -> g' > 0: stay locked; the clutch re-engages without a jerk: T_s and dT_s/dt
      stay continuous (so v, v' and v'' do), which sets omega_e near the synchronous
      omega_e i'/i (the clutch's slip while it closes) and theta_d (the shaft unwinding while
      it is open), see :func:`_locked_shift`; where that omega_e is below the slip speed the
      clutch slips instead (:func:`slip`), as it does where the engine falls to it in gear;
    * open (neutral) -> g > 0: if i v / r >= idle, lock at once with
      omega_e := i (theta_d'_now + v / r), theta_d'_now the twist rate just before (open mode:
      (T_s - k theta_d) / c with T_s = 0), so T_s is continuous, unless that omega_e is below
      the slip speed; else slip;
    * slipping, g -> g' > 0: stay slipping with the new ratio;
    * slipping with i > 0 and the clutch output speed omega_c (:func:`clutch_output_speed`,
      new ratio) already at or above idle, the wheel side above the slip speed: lock at once
      with omega_e := omega_c, which keeps
      theta_d' and T_s of the slipping mode (omega_c is continuous in time while the ratio is
      fixed, so this happens only at a gear change; the lock-up event handles the rest).

    Returns (x, clutch) as a new dict and one of :data:`CLUTCH_STATES`.

    Raises
    ------
    ValueError
        For an unknown clutch state, a ratio that is not finite and >= 0, or the clutch locked
        in neutral.
    """
    if clutch == "locked" and ratio_old == 0.0 and ratio_new > 0.0:
        raise ValueError("clutch locked in neutral: the clutch state and the old ratio disagree")
    x = {k: float(val) for k, val in x.items()}
    return change_gear_compiled(MODEL, x, clutch, ratio_old, ratio_new, P)


# ----------------------------------------------------------------------------- the rule, compiled
# Plain Python in the style of invdyn.forward_kernel.KERNEL (HybridRules.compiled_rules): codegen
# copies these functions verbatim into generated/fp_compiled.py and compiles them with numba; their
# free names (rates_locked, rates_slipping, switch_margin_locked, on_switch_locked, X_*, U_*, P_*,
# N_STATES, N_INPUTS, CLUTCH_*) are that module's. The rates are taken with the throttle closed,
# the brake off and on level road: the rule keeps nothing that they change (see _locked_shift).

def _rule_inputs(ratio):
    """The input vector of the rule's rates at the drive ratio [1]."""
    u = np.zeros(N_INPUTS)
    u[U_drive_ratio] = ratio
    return u


def _clutch_output_speed(x, ratio_twist, ratio, P):
    """Speed of the clutch's gearbox side, i (theta_d' + v / r) [rad/s], at the ratio i = ``ratio``
    with the slipping clutch's twist rate theta_d' (rates_slipping) at ``ratio_twist``: the shaft's
    gearbox end turns at theta_d' + v / r, the gearbox multiplies that by i."""
    w = np.empty(N_STATES + 1)
    rates_slipping(x, _rule_inputs(ratio_twist), P, w)
    return ratio * (w[X_theta_d] + x[X_v] / P[P_wheel_radius])


def _shaft_torque_and_rate(x, ratio, P):
    """Shaft torque T_s = k theta_d + c theta_d' [N m] with the clutch locked at the ratio, and its
    rate dT_s/dt = k theta_d' + c theta_d'' [N m/s], theta_d'' = omega_e' / i - v' / r, from the
    rates of rates_locked."""
    w = np.empty(N_STATES + 1)
    rates_locked(x, _rule_inputs(ratio), P, w)
    k, c = P[P_driveshaft_stiffness], P[P_driveshaft_damping]
    return (k * x[X_theta_d] + c * w[X_theta_d],
            k * w[X_theta_d] + c * (w[X_omega_e] / ratio - w[X_v] / P[P_wheel_radius]))


def _with_shaft_torque(x, omega_e, ratio, T_s, P, out):
    """x with the engine at omega_e [rad/s] and theta_d such that the locked shaft torque at the
    ratio is T_s [N m]: theta_d = (T_s - c theta_d') / k, theta_d' from rates_locked (it does not
    depend on theta_d), into out."""
    out[:] = x
    out[X_omega_e] = omega_e
    w = np.empty(N_STATES + 1)
    rates_locked(out, _rule_inputs(ratio), P, w)
    out[X_theta_d] = (T_s - P[P_driveshaft_damping] * w[X_theta_d]) / P[P_driveshaft_stiffness]


def _shift_residual(x, omega_e, ratio_new, T_s, dT_s, P, trial):
    """dT_s/dt after a locked shift to ``ratio_new`` with the engine at omega_e [rad/s] and the
    shaft torque kept at T_s [N m], less dT_s [N m/s] before it (``trial``: scratch state)."""
    _with_shaft_torque(x, omega_e, ratio_new, T_s, P, trial)
    return _shaft_torque_and_rate(trial, ratio_new, P)[1] - dT_s


def _locked_shift(x, ratio_old, ratio_new, P, out):
    """State after a locked shift i -> i' that keeps T_s and dT_s/dt: v, v' and v'' go on (into out).

    dT_s/dt = k theta_d' + c theta_d'' with theta_d' = omega_e / i - v / r and
    theta_d'' = omega_e' / i - v' / r, omega_e' = (T_e(omega_e, p_i) - T_s / (i eta)) / J_e.
    With T_s and v' unchanged this is one equation in the new omega_e, quadratic through the
    friction term and monotonic near the synchronous speed (k dominates); Newton from there.
    Then theta_d follows from T_s. An instant resynchronisation instead (omega_e i'/i)
    leaves a jump in v'' that the inverse could only absorb with a spike of throttle.
    The brake and the road load (grade included) are the same before and after, and so is v'
    (T_s is): their terms cancel in the residual, so the rates are taken without them.
    """
    T_s, dT_s = _shaft_torque_and_rate(x, ratio_old, P)
    trial = np.empty(N_STATES)
    w = x[X_omega_e] * ratio_new / ratio_old
    for _ in range(20):
        h = 1e-6 * max(abs(w), 1.0)
        slope = (_shift_residual(x, w + h, ratio_new, T_s, dT_s, P, trial)
                 - _shift_residual(x, w - h, ratio_new, T_s, dT_s, P, trial)) / (2 * h)
        step = _shift_residual(x, w, ratio_new, T_s, dT_s, P, trial) / slope
        w -= step
        if abs(step) < 1e-12 * max(abs(w), 1.0):
            break
    _with_shaft_torque(x, w, ratio_new, T_s, P, out)


def change_gear_rule(clutch, x, ratio_old, ratio_new, P, out):
    """The gear change of :func:`change_gear` on arrays: ``clutch`` the clutch state's index in
    :data:`CLUTCH_STATES`, ``x`` the state (``X_<name>`` order), ratios [1] (0 = neutral, checked
    by the caller: finite, >= 0, ``ratio_old`` > 0 while locked), ``P`` the compiled module's
    parameter array; the new state goes into ``out`` (which may be x). Returns the new clutch
    state's index."""
    x = x.copy()                                # out may be x
    out[:] = x
    idle = P[P_idle_speed]
    if ratio_new == 0.0:
        out[X_omega_e] = idle
        return CLUTCH_OPEN
    u_new = _rule_inputs(ratio_new)
    if clutch == CLUTCH_LOCKED:
        _locked_shift(x, ratio_old, ratio_new, P, out)
        if switch_margin_locked(out, u_new, P) < 0.0:
            return CLUTCH_LOCKED
        shifted = out.copy()
        on_switch_locked(shifted, P, out)       # slips: the engine to idle
        return CLUTCH_SLIPPING
    if clutch == CLUTCH_OPEN or ratio_old == 0.0:
        if ratio_new * x[X_v] / P[P_wheel_radius] >= idle:
            out[X_omega_e] = _clutch_output_speed(x, ratio_old, ratio_new, P)
            if switch_margin_locked(out, u_new, P) < 0.0:
                return CLUTCH_LOCKED
    out[X_omega_e] = idle
    omega_c = _clutch_output_speed(out, ratio_new, ratio_new, P)
    if omega_c >= idle and switch_margin_locked(out, u_new, P) < 0.0:
        out[X_omega_e] = omega_c
        return CLUTCH_LOCKED
    return CLUTCH_SLIPPING


def _fuel_rate_locked(x, u, P: FPParams, ops=NUMERIC):
    return sp.fuel_rate(x["omega_e"], x["p_i"], P, ops)


def _fuel_rate_at_idle(x, u, P: FPParams, ops=NUMERIC):
    return sp.fuel_rate(P.idle_speed, x["p_i"], P, ops)


def _drive_force_locked(x, u, P: FPParams, ops=NUMERIC):
    at_rest = {**x, "v": 0.0}
    return (shaft_torque_locked(at_rest, u["drive_ratio"], P) / P.wheel_radius
            - sp.road_load(0.0, u.get("road_grade", 0.0), P, _road_ops(ops))[0])


def _drive_force_slipping(x, u, P: FPParams, ops=NUMERIC):
    return (shaft_torque_slipping(x, u["drive_ratio"], P, ops) / P.wheel_radius
            - sp.road_load(0.0, u.get("road_grade", 0.0), P, _road_ops(ops))[0])


#: [rad/s per N] a driver who brakes does not let the clutch in: the brake force lowers the lock
#: margin by this much (1 N keeps it 1000 rad/s from locking), so a clutch that slipped while
#: braking does not lock again on the shaft's twist rate alone
LOCK_MARGIN_PER_BRAKE_FORCE = 1e3


def _lock_margin(x, u, P: FPParams, ops=NUMERIC):
    """Clutch output speed minus idle, less the brake's hold-off, and at most the wheel-side
    speed's margin over the slip speed: the slipping clutch locks where this rises through 0,
    never where the locked clutch would slip again at once (with the driveshaft winding up,
    the clutch output runs ahead of the wheel side). [rad/s]"""
    reaches = (clutch_output_speed(x, u["drive_ratio"], P, ops) - P.idle_speed
               - LOCK_MARGIN_PER_BRAKE_FORCE * u["brake_force"])
    holds = -slip_margin(x, u["drive_ratio"], P)
    return ops.where(reaches < holds, reaches, holds)


def _slip_margin(x, u, P: FPParams, ops=NUMERIC):
    return slip_margin(x, u["drive_ratio"], P)


def _initial_state(P: FPParams) -> dict:
    omega_idle, p_idle, _ = idle_state(P)
    return {"v": 0.0, "omega_e": omega_idle, "theta_d": 0.0, "p_i": p_idle}


def _engine_speed(x, drive_ratio, P: FPParams) -> float:
    return x["omega_e"]


MODEL = ModelDefinition(
    name="FP",
    description="Flexible power train: vehicle speed, engine speed, driveshaft twist and intake manifold "
                "pressure, eqs. (31)-(36).",
    params=FPParams,
    states=(Signal("v", "m/s", "Vehicle speed"),
            Signal("omega_e", "rad/s", "Engine speed"),
            Signal("theta_d", "rad", "Driveshaft twist at the wheels (both shafts together)"),
            Signal("p_i", "Pa", "Intake manifold pressure")),
    inputs=(Signal("A_eff", "m2", "Effective throttle area"),
            Signal("brake_force", "N", "Brake force at the wheels (opposes motion)"),
            Signal("drive_ratio", "1", "Gearbox times final drive ratio, 0 in neutral"),
            sp.ROAD_GRADE),
    outputs=(Signal("v", "m/s", "Vehicle speed"),),
    rhs=rhs_locked, output=output, nominal=nominal, disturbances=("road_grade",),
    modes=(Mode("traction", free=("A_eff",), rhs=rhs_locked,
                description="clutch locked, throttle tracks the speed, brake released"),
           Mode("braking", free=("brake_force",), rhs=rhs_locked,
                description="clutch locked, brake tracks the speed, throttle held"),
           Mode("launch", free=("A_eff",), held_states=("omega_e",), rhs=rhs_slipping,
                description="clutch slipping, engine held at idle, throttle tracks the speed"),
           Mode("coast", free=("brake_force",), held_states=("omega_e",), rhs=rhs_slipping,
                description="clutch slipping or open (drive_ratio 0: neutral), engine at idle, brake tracks the speed")),
    generated="invdyn.generated.fp_inverse",
    # the forward stepper's clutch states (CLUTCH_STATES); gear changes between steps: change_gear
    driveline=(DrivelineState("open", rhs=rhs_slipping, fuel_rate=_fuel_rate_at_idle, drive_force=_drive_force_slipping),
               DrivelineState("slipping", rhs=rhs_slipping, fuel_rate=_fuel_rate_at_idle,
                              drive_force=_drive_force_slipping, switch_margin=_lock_margin, switches_to="locked",
                              on_switch=lock_up),
               DrivelineState("locked", rhs=rhs_locked, fuel_rate=_fuel_rate_locked, drive_force=_drive_force_locked,
                              switch_margin=_slip_margin, switches_to="slipping", on_switch=slip)),
    # the clutch slips at launch (engine at idle) and locks when the speeds meet: the rules of
    # change_gear, lock_up and slip, the ones the forward stepper applies
    hybrid=HybridRules(
        throttle_modes={"locked": "traction", "slipping": "launch"},
        brake_modes={"locked": "braking", "slipping": "coast", "open": "coast"},
        # FP's mismatch at a lock-up and where a brake phase ends is in v''; the blend's s^2 term
        # grows with the rejoin time, so FP returns fast (measured on NEDC before shifts became
        # jerk-free: no saturation at 0.5 s, 3 saturated samples at 1 s, 825 at 4 s)
        rejoin_time=1.0,
        outputs=("v", "A_eff", "brake_force", "omega_e", "p_i", "F_wheel", "accel", "theta_d"),
        idle_state=idle_state, initial_state=_initial_state, engine_speed=_engine_speed, change_gear=change_gear,
        wheel_force=sp.wheel_force,
        held_at_idle={"slipping": ("omega_e",), "open": ("omega_e",)},
        driveline_of={c: c for c in CLUTCH_STATES}, clutch_of={c: c for c in CLUTCH_STATES},
        compiled_rules=(_rule_inputs, _clutch_output_speed, _shaft_torque_and_rate, _with_shaft_torque,
                        _shift_residual, _locked_shift, change_gear_rule)),
)
