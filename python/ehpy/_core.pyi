# Stubs for the compiled core (checked with mypy.stubtest in .ci/run).
from typing import Any, Callable, final

import numpy as np
import numpy.typing as npt

__all__ = [
    "CIRCUIT_CYLINDER_SIGNALS",
    "CIRCUIT_ROD_SIGNALS",
    "CIRCUIT_SCALAR_SIGNALS",
    "LANES",
    "LAW_MEAS",
    "LAW_REFS",
    "SERVO_METRICS",
    "SERVO_NUMERIC_KEYS",
    "SERVO_SIGNALS",
    "SERVO_STATES",
    "STATUS",
    "ServoStepper",
    "__version__",
    "build_info",
    "circuit_guidance",
    "circuit_metric_names",
    "network_batch",
    "network_check",
    "network_run",
    "servo_guidance",
    "servo_guidance_batch",
    "servo_law",
    "servo_linearization",
    "servo_loop_matrices",
    "servo_operating_point",
    "servo_plant_rhs",
    "servo_rhs",
    "servo_sampled_map",
    "servo_schema",
    "simulate_circuit",
    "simulate_circuit_batch",
    "simulate_servo_batch",
    "status_text",
    "validate_servo",
]

__version__: str
SERVO_SIGNALS: list[str]
SERVO_METRICS: list[str]
SERVO_NUMERIC_KEYS: list[str]
LANES: int
# (model, code, name, text) for every status of "servo" and "circuit"
STATUS: list[tuple[str, int, str, str]]

def status_text(model: str, code: int) -> str: ...
# version, commit, target_arch, target_features (list), simd_path ("avx512" | "avx2" | "portable")
def build_info() -> dict[str, Any]: ...
# (key, default, lower, lower_inclusive, upper, kind "float" | "int")
def servo_schema() -> list[tuple[str, float, float, bool, float, str]]: ...

def validate_servo(
    numbers: dict[str, float], texts: dict[str, str], tables: dict[str, tuple[list[float], list[float]]]
) -> str | None: ...
def simulate_servo_batch(
    numbers: dict[str, float],
    texts: dict[str, str],
    tables: dict[str, tuple[list[float], list[float]]],
    keys: list[str],
    values: npt.NDArray[np.float64],
    keep: bool,
    threads: int | None = None,
    progress: Callable[[int], Any] | None = None,
    max_bytes: float | None = None,
    first_index: int = 0,
) -> dict[str, Any]: ...
# step-size guidance: verdict ("ok" | "inaccurate" | "unstable"), message, warnings, method, dt,
# modes [(name, |λ|, kind, damping, sampling period or None)], limits {method: (dt_max, mode index)},
# sampled_loop (spectral radius, largest period stable all the way down or None) or None
def servo_guidance(
    numbers: dict[str, float], texts: dict[str, str], tables: dict[str, tuple[list[float], list[float]]]
) -> dict[str, Any]: ...
# per run of a batch (keys and values as simulate_servo_batch takes them): the verdict (0 ok,
# 1 inaccurate, 2 unstable, -1 refused values) and the limit dt of the run's method (inf: none)
def servo_guidance_batch(
    numbers: dict[str, float],
    texts: dict[str, str],
    tables: dict[str, tuple[list[float], list[float]]],
    keys: list[str],
    values: npt.NDArray[np.float64],
    threads: int | None = None,
) -> tuple[npt.NDArray[np.int8], npt.NDArray[np.float64]]: ...

# --- circuit (docs/model.md, the circuit): src/circuit.rs ---------------------------------------------------------
CIRCUIT_SCALAR_SIGNALS: list[str]
CIRCUIT_CYLINDER_SIGNALS: list[str]
CIRCUIT_ROD_SIGNALS: list[str]

# the servo's convention: flat dotted numbers (sim.dt, pump.c2, cylinder[2].k, rod.m, ...), texts
# (sim.method) and tables (pump.flow, valve.area, cylinder[1].area) (ehpy.models.circuit.core_args)
def simulate_circuit(
    numbers: dict[str, float], texts: dict[str, str], tables: dict[str, tuple[list[float], list[float]]]
) -> dict[str, Any]: ...
def circuit_guidance(
    numbers: dict[str, float], texts: dict[str, str], tables: dict[str, tuple[list[float], list[float]]]
) -> dict[str, Any]: ...
# a batch: numeric override keys (pump.c2, pump.q_scale, valve.cd, cylinder[1].k, rod.m, ...)
# with values (n, len(keys)); metrics (n, M), names, invalid [(run, reason)]; with keep t, traj,
# traj_cylinder (n, S, T, cylinders) and traj_rod (or None), else all None
def simulate_circuit_batch(
    numbers: dict[str, float],
    texts: dict[str, str],
    tables: dict[str, tuple[list[float], list[float]]],
    keys: list[str],
    values: npt.NDArray[np.float64],
    keep: bool = False,
    threads: int | None = None,
    progress: Callable[[int], Any] | None = None,
) -> dict[str, Any]: ...
def circuit_metric_names(n_cylinders: int, rod: bool = False) -> list[str]: ...

# --- linear analysis: src/linear.rs ---------------------------------------------------------------
SERVO_STATES: list[str]

# (kind "plant" | "backstepping" | "pid", closed-loop matrix with the law inside, held plant (3, 3))
# linearised at load pressure x3 and spool xv, with v_hat = x2
def servo_loop_matrices(
    numbers: dict[str, float],
    texts: dict[str, str],
    tables: dict[str, tuple[list[float], list[float]]],
    x3: float,
    xv: float,
) -> tuple[str, npt.NDArray[np.float64], npt.NDArray[np.float64]]: ...
# the sampled loop's one-period map (balanced coordinates) or None
def servo_sampled_map(
    numbers: dict[str, float],
    texts: dict[str, str],
    tables: dict[str, tuple[list[float], list[float]]],
    x3: float,
    xv: float,
    period: float,
) -> npt.NDArray[np.float64] | None: ...
# (dx, u) of the closed loop at (t, x), x in the order of SERVO_STATES; refs (yd and its first
# three derivatives) and d replace the signals when both are given
def servo_rhs(
    numbers: dict[str, float],
    texts: dict[str, str],
    tables: dict[str, tuple[list[float], list[float]]],
    t: float,
    x: list[float],
    refs: list[float] | None = None,
    d: float | None = None,
) -> tuple[list[float], float]: ...
# the plant's derivatives at (t, x) with u held and load force d (controller states' entries 0)
def servo_plant_rhs(
    numbers: dict[str, float],
    texts: dict[str, str],
    tables: dict[str, tuple[list[float], list[float]]],
    t: float,
    x: list[float],
    u: float,
    d: float,
) -> list[float]: ...
# (u before the limit, controller states' rates, the reference used) of the law from meas = (y, load pressure, x2)
# and the controller states in x, with refs = (yd and its first three derivatives; None: the
# scenario's at t)
def servo_law(
    numbers: dict[str, float],
    texts: dict[str, str],
    tables: dict[str, tuple[list[float], list[float]]],
    t: float,
    x: list[float],
    meas: tuple[float, float, float],
    refs: tuple[float, float, float, float] | None = None,
) -> tuple[float, list[float], list[float]]: ...
# the loop in measurement form at (t, x), u held, load force d, differentiated in the core:
# {"plant": names, "obs": names, "a", "bu", "bd", "cm", "km", "ko", "kr", "gm", "go", "gr": arrays}
def servo_linearization(
    numbers: dict[str, float],
    texts: dict[str, str],
    tables: dict[str, tuple[list[float], list[float]]],
    t: float,
    x: list[float],
    u: float,
    d: float,
) -> dict[str, Any]: ...
# (x3, xv, u, state) of the step-size guidance's operating point (or at the given x3, xv)
def servo_operating_point(
    numbers: dict[str, float],
    texts: dict[str, str],
    tables: dict[str, tuple[list[float], list[float]]],
    x3: float | None = None,
    xv: float | None = None,
) -> tuple[float, float, float, list[float]]: ...

LAW_MEAS: list[str]
LAW_REFS: list[str]

@final
class ServoStepper:
    def __new__(
        cls,
        numbers: dict[str, float],
        texts: dict[str, str],
        tables: dict[str, tuple[list[float], list[float]]],
        keys: list[str],
        values: npt.NDArray[np.float64],
        keep: bool,
        threads: int | None = None,
        first_index: int = 0,
        meas_dict: dict[str, Any] | None = None,
        refs_dict: dict[str, Any] | None = None,
    ) -> ServoStepper: ...
    @property
    def meas(self) -> npt.NDArray[np.float64]: ...
    @property
    def refs(self) -> npt.NDArray[np.float64]: ...
    @property
    def meas_rows(self) -> list[tuple[str, int]]: ...
    @property
    def ref_names(self) -> list[str]: ...
    @property
    def t(self) -> float: ...
    @property
    def done(self) -> bool: ...
    @property
    def n(self) -> int: ...
    def advance(self, u: Any) -> float | None: ...
    def stop(self, status: int) -> None: ...
    def finish(self) -> dict[str, Any]: ...

# --- networks: src/network.rs ---------------------------------------------------------------------
# plan: {"fluid", "nodes", "mech", "components", "sim"} as docs/architecture.md describes; the
# result: {"t": (T,), "signals": {name: (n, T)}, "status": (n,) int32, "t_stop": (n,),
# "message": [str] * n}
def network_check(plan: dict[str, Any]) -> dict[str, list[str]]: ...
def network_run(plan: dict[str, Any]) -> dict[str, Any]: ...
def network_batch(
    plan: dict[str, Any],
    keys: list[str],
    values: npt.NDArray[np.float64],
    threads: int | None = None,
) -> dict[str, Any]: ...
