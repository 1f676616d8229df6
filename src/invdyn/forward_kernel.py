"""The compiled forward step: a power train advanced over one communication step, inputs held.

One algorithm for every model with a :attr:`~invdyn.modeldef.ModelDefinition.driveline`.
``python -m invdyn.codegen`` prints each driveline state's equations as scalar numba code into
``generated/<model>_compiled.py`` (``rates_<state>``, ``drive_force_<state>``,
``switch_margin_<state>``, ``on_switch_<state>``, and ``rates(state, ...)`` etc. choosing by
the state's index) and instantiates this module's kernel there: :data:`KERNEL` are plain Python
functions whose free names (``rates``, ``drive_force``, ``switch_margin``, ``on_switch``,
``N_STATES``, ``SWITCHES_TO``, ``RELEASE_MARGIN``, ``BISECTIONS``) the generated module binds.
Written once, compiled per model with the model's functions as globals: numba can cache that
(with the functions passed in as arguments it cannot, and each call from Python would cost
about 1 ms).

The integrator is classical RK4 on sub-steps no longer than ``max_substep`` and, each one,
short enough for the fastest mode where it starts: |lambda| h <= ``STABLE_LAMBDA_H`` with
|lambda| the spectral radius of the rates' Jacobian (finite differences). So a very stiff
parameter set (a driveshaft 100 times stiffer) or a stiff region (the manifold near ambient at
wide open, where RK4 at 10 ms settled at 78 kPa instead of 98 kPa) takes more sub-steps
instead of blowing up or settling on a false equilibrium.
No error controller chooses steps, so the step path does not hang on round-off. Three events
are located inside a sub-step by bisection on the RK4 step itself:

* stop: the speed (state 0) falls through 0 while moving; the dry-friction brake then holds
  the vehicle (speed and its rate 0) while the drive force from rest does not exceed the brake
  force by ``RELEASE_MARGIN``;
* release: at rest, that drive force rises past the brake force; the vehicle moves off;
* switch: the driveline state's switch margin rises through 0 (a slipping clutch reaching idle
  speed locks; a locked one slips as the engine falls to idle); the state is reset by
  ``on_switch`` and the step goes on in the state it switches to. A switch is armed only where
  its margin is negative at a sub-step's start, so a state just entered cannot switch back at
  the same instant.

The state vector z is the model's states, then fuel mass [kg] and distance [m].
"""
from __future__ import annotations

import importlib

import numpy as np

from .modeldef import param_vector  # noqa: F401 (defined with the model definitions; callers import it here too)

#: [N] the drive force must exceed the brake force by this to move off from rest (a smaller
#: margin lets round-off of a zero net force at rest chatter between stop and release)
RELEASE_MARGIN = 0.1
#: longest RK4 sub-step [s]: the fastest modes of the built-in models (FP's shuffle and twist,
#: SP's manifold; |lambda| below about 100 1/s) give |lambda h| <= 1, inside RK4's stability
#: limit 2.8; halving it changes a replay's speed by far less than the round trip's bound
#: (tests/test_forward_kernel.py)
MAX_SUBSTEP = 0.01
#: largest |lambda| h of a sub-step: RK4 is stable to about 2.8 on the negative real and the
#: imaginary axis; 1 leaves room for the modes to speed up within the step
STABLE_LAMBDA_H = 1.0
#: bisections that locate an event inside a sub-step (to 2^-40 of it)
BISECTIONS = 40


# ----------------------------------------------------------------------------- the kernel
# Plain Python with free names bound by the generated module (see the module docstring);
# codegen copies these functions there verbatim and compiles them with numba.

def _rk4(state, z, u, P, h, at_rest, k, out):
    """One RK4 step of z over h into out; k: (4, N_STATES + 2) scratch. At rest the speed
    and its rate stay 0."""
    m = N_STATES + 2
    tmp = np.empty(m)
    w = np.empty(N_STATES + 1)
    for stage in range(4):
        c = 0.0 if stage == 0 else (0.5 * h if stage < 3 else h)
        for i in range(m):
            tmp[i] = z[i] + (c * k[stage - 1, i] if stage > 0 else 0.0)
        if at_rest:
            tmp[0] = 0.0
        rates(state, tmp[:N_STATES], u, P, w)
        for i in range(N_STATES + 1):
            k[stage, i] = w[i]
        k[stage, N_STATES + 1] = tmp[0]             # distance
        if at_rest:
            k[stage, 0] = 0.0
    for i in range(m):
        out[i] = z[i] + h / 6.0 * (k[0, i] + 2.0 * k[1, i] + 2.0 * k[2, i] + k[3, i])


def _spectral_radius(state, z, u, P):
    """An upper bound of the largest |eigenvalue| of d(rates)/dx at z [1/s]: the Jacobian by
    forward differences, balanced (Osborne's diagonal scaling, three sweeps, which removes the
    units: p_i in Pa beside v in m/s), then its infinity norm. Every induced norm bounds the
    spectral radius from above, so the sub-steps it sets are on the safe side."""
    x = z[:N_STATES].copy()
    f0 = np.empty(N_STATES + 1)
    f1 = np.empty(N_STATES + 1)
    rates(state, x, u, P, f0)
    J = np.empty((N_STATES, N_STATES))
    for j in range(N_STATES):
        dx = 1e-7 * (abs(x[j]) + 1e-3)
        keep = x[j]
        x[j] = keep + dx
        rates(state, x, u, P, f1)
        x[j] = keep
        for i in range(N_STATES):
            J[i, j] = (f1[i] - f0[i]) / dx
    for _sweep in range(3):
        for i in range(N_STATES):
            c = 0.0
            r = 0.0
            for j in range(N_STATES):
                if j != i:
                    c += abs(J[j, i])
                    r += abs(J[i, j])
            if c > 0.0 and r > 0.0:
                f = np.sqrt(r / c)
                for j in range(N_STATES):
                    J[j, i] *= f
                    J[i, j] /= f
    bound = 0.0
    for i in range(N_STATES):
        row = 0.0
        for j in range(N_STATES):
            row += abs(J[i, j])
        bound = max(bound, row)
    return bound


def _held(state, z, u, P, brake_force):
    """Whether the brake holds the vehicle at rest in this state."""
    x = z[:N_STATES].copy()
    x[0] = 0.0
    return drive_force(state, x, u, P) <= brake_force + RELEASE_MARGIN


def _fires(state, z, u, P, at_rest, can_switch, brake_force):
    """Whether an event has happened at z: a stop while moving, a release at rest, or the
    driveline's switch."""
    if at_rest:
        if not _held(state, z, u, P, brake_force):
            return True
    elif z[0] < 0.0:
        return True
    return can_switch and switch_margin(state, z[:N_STATES], u, P) >= 0.0


def advance(state, z, u, P, h, brake_force, max_substep, stop_at_switch):
    """Advance z (in place) over h [s] with the inputs u held, from driveline state index
    ``state``; ``brake_force`` [N]: the brake input (the standstill hold); ``stop_at_switch``:
    end the step at the first switch (z is the state just after it).

    Returns (driveline state index at the end, stops, rhs evaluations, RK4 sub-steps taken,
    time of the last switch after the step's start [s] or -1 without one).
    """
    steps = max(1, int(np.ceil(h / max_substep - 1e-9)))
    hs = h / steps
    k = np.empty((4, N_STATES + 2))
    trial = np.empty(N_STATES + 2)
    reset = np.empty(N_STATES)
    stops, evals, substeps, t_switch = 0, 0, 0, -1.0
    at_rest = z[0] <= 0.0 and _held(state, z, u, P, brake_force)
    if at_rest:
        z[0] = 0.0
    for j in range(steps):
        left = hs
        while left > 0.0:
            can_switch = SWITCHES_TO[state] >= 0 and switch_margin(state, z[:N_STATES], u, P) < 0.0
            # no longer than the fastest mode here allows (the modes speed up along a step: a
            # manifold filling towards wide open, say)
            rho = _spectral_radius(state, z, u, P)
            evals += N_STATES + 1
            h_try = left
            if np.isfinite(rho) and rho * h_try > STABLE_LAMBDA_H:
                h_try = max(STABLE_LAMBDA_H / rho, 1e-9 * hs)
            _rk4(state, z, u, P, h_try, at_rest, k, trial)
            evals += 4
            substeps += 1
            if not _fires(state, trial, u, P, at_rest, can_switch, brake_force):
                z[:] = trial
                left -= h_try
                if left <= 1e-12 * hs:
                    break
                continue
            lo, hi = 0.0, 1.0                       # the event's fraction of the try
            for _b in range(BISECTIONS):
                mid = 0.5 * (lo + hi)
                _rk4(state, z, u, P, mid * h_try, at_rest, k, trial)
                evals += 4
                if _fires(state, trial, u, P, at_rest, can_switch, brake_force):
                    hi = mid
                else:
                    lo = mid
            _rk4(state, z, u, P, hi * h_try, at_rest, k, trial)
            evals += 4
            z[:] = trial
            left -= hi * h_try
            if at_rest:
                if not _held(state, z, u, P, brake_force):
                    at_rest = False                 # released: moves off from here
                elif can_switch:
                    on_switch(state, z[:N_STATES], P, reset)
                    z[:N_STATES] = reset
                    state = SWITCHES_TO[state]
                    t_switch = (j + 1) * hs - left
                    if stop_at_switch:
                        return state, stops, evals, substeps, t_switch
            elif z[0] <= 0.0:
                z[0] = 0.0
                stops += 1
                at_rest = _held(state, z, u, P, brake_force)
            elif can_switch:
                on_switch(state, z[:N_STATES], P, reset)
                z[:N_STATES] = reset
                state = SWITCHES_TO[state]
                t_switch = (j + 1) * hs - left
                if stop_at_switch:
                    return state, stops, evals, substeps, t_switch
            if left <= 1e-12 * hs:
                break
    if z[0] < 0.0:
        z[0] = 0.0
    return state, stops, evals, substeps, t_switch


def pid_controls(state, z, u, P, t, integral, neutral, cyc_t, cyc_v, driver, i_brake):
    """The PID driver's reading at time t [s] in the state z: (demand, A_eff, brake_force, speed
    error). ``integral`` [m]: the error's integral; ``neutral``: no gear engaged (the idle
    controller holds the throttle); ``cyc_t``, ``cyc_v``: the cycle [s], [m/s], linear between
    rows; ``driver``: :data:`PID_DRIVER` fields in order. The derivative term acts on the error's
    rate: the cycle's slope minus the model's acceleration with the brake off (``u`` with
    u[i_brake] = 0), as a continuous PID's would."""
    kp, ki, kd, brake_gain = driver[0], driver[1], driver[2], driver[3]
    area_min, area_max, area_idle, hold_force = driver[4], driver[5], driver[6], driver[7]
    v = max(z[0], 0.0)
    v_cycle = np.interp(t, cyc_t, cyc_v)
    err = v_cycle - v
    demand = kp * err + ki * integral
    if kd != 0.0:
        slope = 0.0
        if cyc_t[0] <= t < cyc_t[-1]:
            j = min(max(np.searchsorted(cyc_t, t, side="right") - 1, 0), len(cyc_t) - 2)
            slope = (cyc_v[j + 1] - cyc_v[j]) / (cyc_t[j + 1] - cyc_t[j])
        x = z[:N_STATES].copy()
        x[0] = v
        free = u.copy()
        free[i_brake] = 0.0
        w = np.empty(N_STATES + 1)
        rates(state, x, free, P, w)
        demand += kd * (slope - w[0])
    area = area_idle if neutral else min(max(demand, area_min), area_max)
    brake = brake_gain * max(area_min - demand, 0.0)
    if v_cycle <= 0.0 and v < 0.1:
        brake = max(brake, hold_force)
    return demand, area, brake, err


def pid_advance(state, z, control, u, P, t0, h, cyc_t, cyc_v, driver, i_area, i_brake, neutral, max_substep):
    """Advance z (in place) over h [s] under the PID driver sampled every ``driver``'s control
    period: at each sample it reads the state (:func:`pid_controls`) and sets u[i_area] (A_eff)
    and u[i_brake] (brake force), held until the next (a zero-order hold, as a controller on a
    bus); the rest of u is held over h. ``control`` (in place): [the error's integral [m]], which
    stops at full throttle with the error positive and in neutral (anti-windup).

    Returns (driveline state index at the end, stops, rhs evaluations, RK4 sub-steps, time of the
    last switch after t0 [s] or -1 without one).
    """
    samples = max(1, int(np.ceil(h / driver[8] - 1e-9)))
    hs = h / samples
    stops, evals, substeps, t_switch = 0, 0, 0, -1.0
    for j in range(samples):
        demand, area, brake, err = pid_controls(state, z, u, P, t0 + j * hs, control[0], neutral, cyc_t, cyc_v,
                                                driver, i_brake)
        u[i_area] = area
        u[i_brake] = brake
        state, s, e, n, ts = advance(state, z, u, P, hs, brake, max_substep, False)
        stops += s
        evals += e
        substeps += n
        if ts >= 0.0:
            t_switch = j * hs + ts
        if not ((demand >= driver[5] and err > 0.0) or neutral):
            control[0] += err * hs
    return state, stops, evals, substeps, t_switch


#: the kernel's functions, in the order codegen writes them
KERNEL = (_rk4, _spectral_radius, _held, _fires, advance, pid_controls, pid_advance)
#: the fields of the ``driver`` array of :func:`pid_controls`, in order
PID_DRIVER = ("kp", "ki", "kd", "brake_gain", "throttle_area_min", "throttle_area_max", "idle_throttle_area",
              "brake_hold_force", "control_period")


class DrivelineStepper:
    """A model's compiled forward step (its generated ``<model>_compiled`` module), bound to a
    parameter set: :meth:`advance` moves a state vector over one step in a driveline state."""

    def __init__(self, model, P, max_substep: float = MAX_SUBSTEP):
        if not model.driveline:
            raise ValueError(f"model {model.name} has no driveline states to step")
        if not (np.isfinite(max_substep) and max_substep > 0.0):
            raise ValueError(f"max_substep must be positive, got {max_substep} s")
        self._gen = importlib.import_module(model.compiled)
        self.P = param_vector(P, self._gen)
        self.max_substep = float(max_substep)
        self._states = self._gen.DRIVELINE
        #: the order of z's model states and of u's inputs
        self.states, self.inputs = self._gen.STATES, self._gen.INPUTS
        self._brake = self.inputs.index("brake_force")
        self._area, self._ratio = self.inputs.index("A_eff"), self.inputs.index("drive_ratio")
        self.evaluations = 0

    def advance(self, z: np.ndarray, state: str, u: np.ndarray, h: float,
                stop_at_switch: bool = False) -> tuple[str, int, float | None]:
        """Advance ``z`` (model states, fuel mass [kg], distance [m]; in place) over ``h`` [s] with
        ``u`` (the model's inputs, in order) held, from driveline state ``state``; with
        ``stop_at_switch`` only up to the first switch of the driveline state.
        Returns (the driveline state at the end, stops, time of the last switch after the step's
        start [s] or None; with ``stop_at_switch`` the step ends there)."""
        if len(u) != len(self.inputs):      # the compiled code does not check its indices
            raise ValueError(f"u needs the {len(self.inputs)} inputs {self.inputs}, got {len(u)} values")
        end, stops, evals, _, t_switch = self._gen.advance(self._states.index(state), z, u, self.P, float(h),
                                                 float(u[self._brake]), self.max_substep, bool(stop_at_switch))
        self.evaluations += evals
        return self._states[end], stops, (t_switch if t_switch >= 0.0 else None)

    def advance_driven(self, z: np.ndarray, state: str, u: np.ndarray, t0: float, h: float, cycle_time: np.ndarray,
                       cycle_speed: np.ndarray, driver: np.ndarray, control: np.ndarray) -> tuple[str, int, int, float | None]:
        """As :meth:`advance` from t0 [s], with ``u``'s throttle and brake set by the PID driver
        (:func:`pid_advance`; ``driver``: the :data:`PID_DRIVER` array; ``control``: its integral,
        in place) on the cycle (``cycle_time`` [s], ``cycle_speed`` [m/s]).
        Returns (the driveline state at the end, stops, RK4 sub-steps, time of the last switch
        after t0 [s] or None)."""
        if len(u) != len(self.inputs):
            raise ValueError(f"u needs the {len(self.inputs)} inputs {self.inputs}, got {len(u)} values")
        neutral = u[self._ratio] == 0.0
        end, stops, evals, substeps, t_switch = self._gen.pid_advance(
            self._states.index(state), z, control, u, self.P, float(t0), float(h), cycle_time, cycle_speed, driver,
            self._area, self._brake, bool(neutral), self.max_substep)
        self.evaluations += evals
        return self._states[end], stops, substeps, (t_switch if t_switch >= 0.0 else None)

    def pid_controls(self, z: np.ndarray, state: str, u: np.ndarray, t: float, control: np.ndarray,
                     cycle_time: np.ndarray, cycle_speed: np.ndarray, driver: np.ndarray) -> tuple[float, float, float, float]:
        """The PID driver's (demand [m2], A_eff [m2], brake_force [N], speed error [m/s]) at t [s]
        in the state z (:func:`pid_controls`), as :meth:`advance_driven` reads them."""
        neutral = u[self._ratio] == 0.0
        return self._gen.pid_controls(self._states.index(state), z, u, self.P, float(t), float(control[0]),
                                      bool(neutral), cycle_time, cycle_speed, driver, self._brake)
