"""Diesel gas flow with EGR and VGT (DE), Froberg & Nielsen 2008 eqs. (44)-(49), as one definition.

States x = (p_i, p_e, omega_t, A_egr): intake and exhaust manifold pressure, turbocharger
speed and EGR valve area. Inputs: the EGR valve area command ``u_egr`` [m2] and the VGT
effective area ``A_vgt`` [m2]. Outputs: the normalised air-fuel ratio ``lambda`` [1] and the
EGR fraction ``x_egr`` [1] of the cylinder charge. Engine speed and fuel flow are parameters
(the paper: "the fuel flow and engine speed are considered to be model parameters").

A mean-value model in the spirit of Wahlstrom's EGR/VGT model, simplified as in the paper:

- isothermal intake manifold (volume ``intake_manifold_volume``, temperature
  ``intake_temperature``) filled by the compressor and the EGR flow and emptied by the
  cylinders (speed-density flow, constant volumetric efficiency);
- isothermal exhaust manifold filled by the cylinders (air plus fuel) and emptied by the
  turbine and the EGR valve;
- EGR flow through the valve area and the compressible-flow function Psi of p_i / p_e
  (regularised near 1, where the exact Psi has an infinite slope, by a C1 quadratic);
- turbine flow through the VGT area, W_t = A_vgt p_e sqrt(1 - (p_a/p_e)^K_t) / sqrt(R T_e);
  turbine power from the isentropic enthalpy drop over p_e -> p_a times an efficiency;
- compressor mass flow proportional to the turbo speed (W_c = k_c omega_t: this is what makes
  lambda = c17 omega_t in eq. 48) and compressor power from the isentropic temperature rise
  over p_a -> p_i divided by an efficiency;
- turbo speed from the power balance, J_t omega_t omega_t' = P_t - P_c;
- first-order EGR actuator A_egr' = (u_egr - A_egr) / tau_egr.

With these physical parameters the paper's lumped coefficients c1..c19 of eqs. (44)-(49)
are all reproduced in form: e.g. c1 = -eta_v V_d omega_e / (4 pi V_i) gives the stable
zero-dynamics eigenvalue directly (the p_i-equation decouples once lambda and x_egr are
fixed), and the unstable one is the exhaust manifold filling against a turbine whose flow is
set by the power it must deliver.

Parameter sources. No values of the paper's thesis [29] are available; the values are those of
a typical 13 L heavy-duty diesel at 1500 rpm and mid-high load (about 1300 N m), with the
manifold volumes and the turbo inertia of the size Wahlstrom reports for a Scania 13 L engine
(about 20 L per manifold, a few 1e-4 kg m2), fine-tuned so that the zero dynamics at the
paper's stationary point linearise to the paper's eigenvalues -6.8 and +15.8 and the slowest
forward eigenvalue (the turbo) is the paper's -1.26. Two coefficients are calibrated so that
the paper's point is stationary, the compressor flow coefficient and the turbine efficiency
(:func:`calibrate_stationary` recomputes them for other parameter values).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from .modeldef import Mode, ModelDefinition, Signal, param_field as _p
from .ops import NUMERIC

RPM = 2.0 * math.pi / 60.0
"""One revolution per minute. [rad/s]"""

PAPER_POINT = {"p_i": 2.06e5, "p_e": 2.41e5, "omega_t": 7001.0, "A_egr": 1.0e-4}
"""The stationary point at which the paper linearises the zero dynamics (Sec. IV-B)."""

PAPER_EIGENVALUES = {"zero_dynamics": (-6.8, 15.8), "forward": (-18.2, -12.7, -5.00, -1.26)}
"""The paper's eigenvalues at :data:`PAPER_POINT`. [1/s]"""


@dataclass(frozen=True)
class DEParams:
    """Parameters of the diesel gas-flow model: a typical 13 L heavy-duty diesel at 1500 rpm.

    Every field carries its SI unit, a one-line justification and its valid range in
    ``dataclasses.fields(DEParams)[i].metadata``. Change values with :meth:`replace`.
    """

    # --- operating point (the paper: model parameters)
    engine_speed: float = _p(1500.0 * RPM, "rad/s", "Engine speed, 1500 rpm (typical heavy-duty cruise speed).", 500.0 * RPM, 2500.0 * RPM)
    fuel_flow: float = _p(0.0115, "kg/s", "Fuel mass flow, 41 kg/h: about 1300 N m at 1500 rpm for a 13 L engine (42 % brake efficiency).", 1e-4, 0.05)
    # --- engine and manifolds
    engine_displacement: float = _p(0.013, "m3", "Displaced volume of a 13 L six-cylinder heavy-duty diesel.", 1e-3, 0.03)
    volumetric_efficiency: float = _p(0.87, "1", "Volumetric efficiency, held constant (typical 0.85-0.95 for a turbo diesel).", 0.3, 1.2)
    intake_manifold_volume: float = _p(0.0208, "m3", "Intake manifold with intercooler piping (Wahlstrom's Scania 13 L: about 0.022 m3); tuned for the stable zero-dynamics eigenvalue -6.8 1/s.", 1e-3, 0.2)
    exhaust_manifold_volume: float = _p(0.0191, "m3", "Exhaust manifold up to the turbine (Wahlstrom's Scania 13 L: about 0.020 m3); tuned for the unstable zero-dynamics eigenvalue +15.8 1/s.", 1e-3, 0.2)
    intake_temperature: float = _p(320.0, "K", "Intake manifold temperature after intercooler and EGR cooler mixing.", 250.0, 450.0)
    exhaust_temperature: float = _p(800.0, "K", "Exhaust manifold temperature at mid-high load, held constant.", 400.0, 1200.0)
    ambient_pressure: float = _p(101325.0, "Pa", "Standard atmosphere at the compressor inlet and the turbine outlet.", 5e4, 1.2e5)
    ambient_temperature: float = _p(298.0, "K", "Air temperature at the compressor inlet (25 degC).", 230.0, 330.0)
    gas_constant: float = _p(287.0, "J/(kg.K)", "Specific gas constant of air, used for the exhaust gas as well.", 270.0, 300.0)
    air_heat_capacity_ratio: float = _p(1.4, "1", "Ratio of specific heats of air (compressor; c_p = gamma R / (gamma - 1)).", 1.2, 1.45)
    exhaust_heat_capacity_ratio: float = _p(1.3, "1", "Ratio of specific heats of hot exhaust gas (EGR valve and turbine).", 1.15, 1.4)
    stoichiometric_afr: float = _p(14.57, "1", "Stoichiometric air-fuel ratio of diesel fuel.", 10.0, 20.0)
    # --- EGR valve
    egr_time_constant: float = _p(0.08, "s", "Time constant of the EGR valve actuator (first order).", 1e-3, 5.0)
    egr_psi_linear_ratio: float = _p(0.95, "1", "p_i/p_e above which Psi is replaced by a C1 quadratic reaching 0 at p_i = p_e (exact Psi' -> -inf there).", 0.6, 0.999)
    egr_area_max: float = _p(4.0e-4, "m2", "Largest effective EGR valve area (feasibility check only).", 1e-6, 1e-2)
    # --- turbocharger
    turbo_inertia: float = _p(2.33e-4, "kg.m2", "Turbocharger rotor inertia (Wahlstrom's Scania 13 L: a few 1e-4 kg m2); tuned for the slowest forward eigenvalue -1.26 1/s.", 1e-5, 1e-2)
    compressor_flow_coefficient: float = _p(4.17598e-05, "kg/rad", "Compressor mass flow per turbo speed, W_c = k_c omega_t; calibrated so the paper's point is stationary (0.292 kg/s at 7001 rad/s).", 1e-7, 1e-3)
    compressor_efficiency: float = _p(0.73, "1", "Isentropic compressor efficiency near the operating line.", 0.3, 0.9)
    turbine_efficiency: float = _p(0.491742, "1", "Turbine isentropic times mechanical efficiency; calibrated so the paper's point is stationary.", 0.2, 0.9)
    turbine_flow_exponent: float = _p(1.5, "1", "Exponent K_t of the turbine flow W_t ~ sqrt(1 - (p_a/p_e)^K_t) (Wahlstrom's turbine flow model).", 1.0, 3.0)
    vgt_area_max: float = _p(1.2e-3, "m2", "Effective VGT area fully open (feasibility check only).", 1e-5, 1e-2)

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            lo, hi = f.metadata.get("min"), f.metadata.get("max")
            if not np.isfinite(value):
                raise ValueError(f"{f.name} must be finite, got {value}")
            if (lo is not None and value < lo) or (hi is not None and value > hi):
                raise ValueError(f"{f.name} = {value} {f.metadata['unit']} is outside [{lo}, {hi}]")

    def replace(self, **changes) -> "DEParams":
        """A copy with some values changed (validated again)."""
        return replace(self, **changes)


# ----------------------------------------------------------------------------- flows
def psi(pressure_ratio, gamma, linear_ratio, ops=NUMERIC):
    """Compressible-flow function Psi(Pi) of a restriction, Pi = downstream / upstream. [1]

    Choked (constant) below the critical ratio; above ``linear_ratio`` a quadratic in
    (1 - Pi) that matches Psi and Psi' there and reaches 0 at Pi = 1 with a finite slope
    (negative beyond: reverse flow on the same curve).
    """
    g = gamma
    c = 2.0 * g / (g - 1.0)
    crit = (2.0 / (g + 1.0)) ** (g / (g - 1.0))
    pr = ops.clip(pressure_ratio, crit, linear_ratio)
    exact = ops.sqrt(c * (pr ** (2.0 / g) - pr ** ((g + 1.0) / g)))
    lin = linear_ratio
    psi0 = ops.sqrt(c * (lin ** (2.0 / g) - lin ** ((g + 1.0) / g)))
    slope = -c * (2.0 / g * lin ** (2.0 / g - 1.0) - (g + 1.0) / g * lin ** (1.0 / g)) / (2.0 * psi0)  # -Psi'(lin) > 0
    w0 = 1.0 - lin
    b = (slope * w0 - psi0) / w0**2
    a = slope - 2.0 * b * w0
    w = 1.0 - pressure_ratio
    return ops.where(pressure_ratio > lin, a * w + b * w * w, exact)


def cylinder_flow(p_i, P: DEParams, ops=NUMERIC):
    """Gas mass flow into the cylinders (four-stroke speed-density). [kg/s]"""
    return P.volumetric_efficiency * P.engine_displacement * P.engine_speed * p_i / (4.0 * ops.pi * P.gas_constant * P.intake_temperature)


def egr_flow(p_i, p_e, A_egr, P: DEParams, ops=NUMERIC):
    """EGR mass flow from the exhaust to the intake manifold. [kg/s]"""
    return A_egr * p_e / ops.sqrt(P.gas_constant * P.exhaust_temperature) * psi(
        p_i / p_e, P.exhaust_heat_capacity_ratio, P.egr_psi_linear_ratio, ops)


def compressor_flow(omega_t, P: DEParams, ops=NUMERIC):
    """Fresh air mass flow through the compressor, proportional to the turbo speed. [kg/s]"""
    return P.compressor_flow_coefficient * omega_t


def turbine_flow(p_e, A_vgt, P: DEParams, ops=NUMERIC):
    """Exhaust mass flow through the variable-geometry turbine. [kg/s]"""
    return A_vgt * p_e / ops.sqrt(P.gas_constant * P.exhaust_temperature) * ops.sqrt(
        1.0 - (P.ambient_pressure / p_e) ** P.turbine_flow_exponent)


def compressor_power(p_i, omega_t, P: DEParams, ops=NUMERIC):
    """Power the compressor takes from the turbo shaft. [W]"""
    g = P.air_heat_capacity_ratio
    cp = g * P.gas_constant / (g - 1.0)
    rise = (p_i / P.ambient_pressure) ** ((g - 1.0) / g) - 1.0
    return compressor_flow(omega_t, P, ops) * cp * P.ambient_temperature * rise / P.compressor_efficiency


def turbine_power(p_e, A_vgt, P: DEParams, ops=NUMERIC):
    """Power the turbine delivers to the turbo shaft. [W]"""
    g = P.exhaust_heat_capacity_ratio
    cp = g * P.gas_constant / (g - 1.0)
    drop = 1.0 - (P.ambient_pressure / p_e) ** ((g - 1.0) / g)
    return P.turbine_efficiency * turbine_flow(p_e, A_vgt, P, ops) * cp * P.exhaust_temperature * drop


# ----------------------------------------------------------------------------- the model
def rhs(x, u, P: DEParams, ops=NUMERIC):
    """dx/dt for state ``x`` and inputs ``u`` (dicts by name): eqs. (44)-(47)."""
    p_i, p_e, omega_t, A_egr = x["p_i"], x["p_e"], x["omega_t"], x["A_egr"]
    w_cyl = cylinder_flow(p_i, P, ops)
    w_egr = egr_flow(p_i, p_e, A_egr, P, ops)
    w_c = compressor_flow(omega_t, P, ops)
    w_t = turbine_flow(p_e, u["A_vgt"], P, ops)
    return {
        "p_i": P.gas_constant * P.intake_temperature / P.intake_manifold_volume * (w_c + w_egr - w_cyl),
        "p_e": P.gas_constant * P.exhaust_temperature / P.exhaust_manifold_volume * (w_cyl + P.fuel_flow - w_t - w_egr),
        "omega_t": (turbine_power(p_e, u["A_vgt"], P, ops) - compressor_power(p_i, omega_t, P, ops)) / (P.turbo_inertia * omega_t),
        "A_egr": (u["u_egr"] - A_egr) / P.egr_time_constant,
    }


def output(x, P: DEParams, ops=NUMERIC):
    """Outputs: normalised air-fuel ratio and EGR fraction, eqs. (48)-(49)."""
    w_c = compressor_flow(x["omega_t"], P, ops)
    w_egr = egr_flow(x["p_i"], x["p_e"], x["A_egr"], P, ops)
    return {"lambda": w_c / (P.fuel_flow * P.stoichiometric_afr), "x_egr": w_egr / (w_c + w_egr)}


STATE_NAMES = ("p_i", "p_e", "omega_t", "A_egr")
INPUT_NAMES = ("u_egr", "A_vgt")
OUTPUT_NAMES = ("lambda", "x_egr")


def _vec(d, names):
    return np.array([d[n] for n in names], dtype=float)


def stationary_inputs_at(x, P: DEParams):
    """Inputs (u_egr, A_vgt) that hold A_egr and p_e at the state ``x`` stationary; the other
    two rates are then what the state's own balance leaves (zero only at a true stationary point)."""
    w_cyl = cylinder_flow(x["p_i"], P)
    w_egr = egr_flow(x["p_i"], x["p_e"], x["A_egr"], P)
    w_t = w_cyl + P.fuel_flow - w_egr
    return {"u_egr": float(x["A_egr"]), "A_vgt": float(w_t / turbine_flow(x["p_e"], 1.0, P))}


def stationary_state(u, P: DEParams, guess=None):
    """The stationary state for constant inputs ``u`` (Newton from ``guess``, default the
    paper's point). Raises ValueError if none is found."""
    from scipy.optimize import fsolve

    x0 = _vec(guess or PAPER_POINT, STATE_NAMES)

    def f(z):
        r = rhs(dict(zip(STATE_NAMES, z * x0)), u, P)
        return _vec(r, STATE_NAMES) / x0 * np.array([1.0, 1.0, 1.0, P.egr_time_constant])

    z, info, ok, msg = fsolve(f, np.ones(4), full_output=True, xtol=1e-13)
    x = dict(zip(STATE_NAMES, z * x0))
    if ok != 1 or np.max(np.abs(f(z))) > 1e-9:
        raise ValueError(f"DE: no stationary state found for inputs {u}: {msg}")
    return {k: float(v) for k, v in x.items()}


def calibrate_stationary(P: DEParams, point=None) -> DEParams:
    """``P`` with the compressor flow coefficient and the turbine efficiency that make ``point``
    (default: the paper's) stationary with the EGR valve held at its ``A_egr``.

    The intake balance fixes the compressor flow (W_c = W_cyl - W_egr), the turbo power balance
    the turbine efficiency (the exhaust balance then gives the VGT area).
    """
    x = dict(point or PAPER_POINT)
    w_egr = egr_flow(x["p_i"], x["p_e"], x["A_egr"], P)
    w_c = cylinder_flow(x["p_i"], P) - w_egr
    P1 = P.replace(compressor_flow_coefficient=float(w_c / x["omega_t"]))
    A_vgt = stationary_inputs_at(x, P1)["A_vgt"]
    eta_t = P1.turbine_efficiency * compressor_power(x["p_i"], x["omega_t"], P1) / turbine_power(x["p_e"], A_vgt, P1)
    return P1.replace(turbine_efficiency=float(eta_t))


def stationary_for_outputs(lam: float, x_egr: float, P: DEParams, guess=None):
    """The stationary state and inputs at which the outputs are ``lam`` and ``x_egr`` [1].

    omega_t and A_egr follow from the outputs (:func:`psi_inverse_closed_form`); p_i, p_e and
    A_vgt from the three balances. Returns (x, u) dicts; raises ValueError if none is found.
    """
    from scipy.optimize import fsolve

    x0 = guess or PAPER_POINT
    u0 = stationary_inputs_at(x0, P)
    z0 = np.array([x0["p_i"], x0["p_e"], u0["A_vgt"]])

    def state(z):
        rest = psi_inverse_closed_form((z[0], z[1]), (lam, x_egr), P)
        return {"p_i": z[0], "p_e": z[1], **rest}

    def f(q):
        z = q * z0
        x = state(z)
        r = rhs(x, {"u_egr": x["A_egr"], "A_vgt": z[2]}, P)
        return np.array([r["p_i"] / z0[0], r["p_e"] / z0[1], r["omega_t"] / x["omega_t"]])

    q, info, ok, msg = fsolve(f, np.ones(3), full_output=True, xtol=1e-13)
    if ok != 1 or not np.all(np.isfinite(q)) or np.max(np.abs(f(q))) > 1e-9:
        raise ValueError(f"DE: no stationary point with lambda = {lam:g}, x_egr = {x_egr:g}: {msg}")
    z = q * z0
    x = {k: float(v) for k, v in state(z).items()}
    return x, {"u_egr": x["A_egr"], "A_vgt": float(z[2])}


def nominal(P: DEParams):
    """Stationary operating point near the paper's: inputs that hold the paper's p_e and A_egr,
    and the state they keep stationary. Returns (x, u) dicts."""
    u = stationary_inputs_at(PAPER_POINT, P)
    return stationary_state(u, P), u


def jacobian(x, u, P: DEParams, rel=1e-6):
    """df/dx of the forward model at (x, u) by central differences (4 x 4, state order)."""
    x0 = _vec(x, STATE_NAMES)
    out = np.zeros((4, 4))
    for j in range(4):
        d = np.zeros(4)
        d[j] = rel * max(abs(x0[j]), 1e-12)
        hi = _vec(rhs(dict(zip(STATE_NAMES, x0 + d)), u, P), STATE_NAMES)
        lo = _vec(rhs(dict(zip(STATE_NAMES, x0 - d)), u, P), STATE_NAMES)
        out[:, j] = (hi - lo) / (2.0 * d[j])
    return out


def forward_eigenvalues(x, u, P: DEParams) -> np.ndarray:
    """Eigenvalues of the forward model linearised at (x, u), sorted by real part. [1/s]"""
    ev = np.linalg.eigvals(jacobian(x, u, P))
    return ev[np.argsort(ev.real)]


MODEL = ModelDefinition(
    name="DE",
    params=DEParams,
    states=(
        Signal("p_i", "Pa", "Intake manifold pressure"),
        Signal("p_e", "Pa", "Exhaust manifold pressure"),
        Signal("omega_t", "rad/s", "Turbocharger speed"),
        Signal("A_egr", "m2", "Effective EGR valve area (actuator state)"),
    ),
    inputs=(
        Signal("u_egr", "m2", "EGR valve area command (first-order actuator input)"),
        Signal("A_vgt", "m2", "Effective area of the variable-geometry turbine"),
    ),
    outputs=(
        Signal("lambda", "1", "Normalised air-fuel ratio of the fresh charge, W_c / (W_f AFs)"),
        Signal("x_egr", "1", "EGR fraction of the cylinder charge, W_egr / (W_c + W_egr)"),
    ),
    rhs=rhs,
    output=output,
    modes=(
        Mode("gas_flow", free=("u_egr", "A_vgt"), eta=("p_i", "p_e"),
             description="EGR valve and VGT track lambda and x_egr; eta = (p_i, p_e) as in eq. (50)"),
    ),
    nominal=nominal,
    generated="invdyn.generated.de_inverse",
    description=(
        "Diesel engine gas flow with EGR and VGT (DE), eqs. (44)-(49): states p_i, p_e, omega_t, A_egr; "
        "inputs u_egr, A_vgt; outputs lambda, x_egr; vector relative degree (1, 1), unstable zero dynamics."
    ),
)
"""The DE definition inverted by the engine. psi^-1 is not explicit for the engine (x_egr is
rational in A_egr), so eta is fixed to (p_i, p_e) and psi^-1 is solved numerically at run time
(:mod:`invdyn.stable_inversion`)."""


def psi_inverse_closed_form(eta, Y, P: DEParams):
    """psi^-1 by hand: (omega_t, A_egr) from eta = (p_i, p_e) and the outputs (lambda, x_egr).

    Used by the tests as an oracle for the generic numeric psi^-1 of the runtime.
    """
    p_i, p_e = eta
    lam, xe = Y
    omega_t = lam * P.fuel_flow * P.stoichiometric_afr / P.compressor_flow_coefficient
    w_c = compressor_flow(omega_t, P)
    w_egr = w_c * xe / (1.0 - xe)
    return {"omega_t": omega_t, "A_egr": w_egr / egr_flow(p_i, p_e, 1.0, P)}
