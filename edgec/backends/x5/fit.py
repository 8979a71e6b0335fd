"""Fitting the BPU constants of the X5 cost model to measured latencies, cross-validated.

Four constants are fitted on a grid (:class:`Grid`): the conv efficiency, the fixed cycles per
BPU op, the DDR bandwidth the BPU sees and the largest activation kept on chip. Each model of
the calibration set is costed once per on-chip size with the others at reference values
(:func:`features`); since compute cycles scale as 1 / efficiency and DDR cycles as
1 / bandwidth, the latency at any grid point is then array arithmetic (:meth:`Features.latency`),
the same number :class:`~edgec.backends.x5.cost.CostModel` gives (checked by
:func:`features`).

A fit minimises the weighted RMS log error over the models it is given (``Features.weight``),
plus a small pull (:data:`PRIOR_WEIGHT`) towards the middle of the grid that only decides
between fits that are equally good: with as many constants as models, several are.
:func:`leave_one_out` fits each model's constants on the others and predicts it;
:func:`sensitivity` says how far each constant can be pinned away from its fit before the
leave-one-out worst error grows by ``points``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import onnx_ir as ir

from edgec.backends.x5.hardware import Hardware
from edgec.backends.x5.opclass import MAC_CLASSES

CONSTANTS = ("conv_efficiency", "bpu_op_overhead_cycles", "ddr_bandwidth_bytes_per_s", "bpu_onchip_tensor_bytes")
MATMUL_VS_CONV = 0.8  # activation x activation MatMul efficiency relative to conv (hardware.json)
PRIOR_WEIGHT = 0.005  # RMS log error worth one grid-width of distance from the grid's middle
MIB = 2**20


@dataclass(frozen=True)
class Grid:
    """The values each fitted constant may take (physically sensible ranges)."""

    conv_efficiency: tuple[float, ...] = tuple(round(0.10 + 0.005 * i, 3) for i in range(33))  # 0.10-0.26
    bpu_op_overhead_cycles: tuple[float, ...] = tuple(float(c) for c in range(1000, 8001, 250))  # 1-8 us
    ddr_bandwidth_bytes_per_s: tuple[float, ...] = tuple(5e9 + 0.25e9 * i for i in range(32))  # 5-12.75 GB/s
    bpu_onchip_tensor_bytes: tuple[float, ...] = tuple(m * MIB for m in (0.5, 1, 1.5, 2, 3, 4))

    def values(self, name: str) -> np.ndarray:
        return np.asarray(getattr(self, name), dtype=float)

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(len(getattr(self, n)) for n in CONSTANTS)


def hardware_with(hw: Hardware, constants: Mapping[str, float]) -> Hardware:
    """``hw`` with the fitted constants replaced (the MatMul efficiency follows the conv's)."""
    overrides: dict[str, object] = {}
    for name, value in constants.items():
        if name == "conv_efficiency":
            eff = dict(hw["bpu_mac_efficiency"])
            eff["conv"], eff["matmul"] = float(value), round(MATMUL_VS_CONV * float(value), 4)
            overrides["bpu_mac_efficiency"] = eff
        else:
            overrides[name] = int(value) if name == "bpu_onchip_tensor_bytes" else float(value)
    return hw.with_overrides(**overrides)


def constants_of(hw: Hardware) -> dict[str, float]:
    return {
        "conv_efficiency": float(hw["bpu_mac_efficiency"]["conv"]),
        "bpu_op_overhead_cycles": float(hw["bpu_op_overhead_cycles"]),
        "ddr_bandwidth_bytes_per_s": float(hw["ddr_bandwidth_bytes_per_s"]),
        "bpu_onchip_tensor_bytes": float(hw["bpu_onchip_tensor_bytes"]),
    }


@dataclass
class Features:
    """What one model's BPU latency is made of, per costed BPU op (``mac_cycles`` at
    efficiency 1, ``other_cycles`` of the vector unit, ``ddr_bytes`` per on-chip size)."""

    name: str
    measured_s: float
    fixed_s: float  # I/O conversions, the runtime call, CPU ops, transfers: no BPU constant changes them
    mac_cycles: np.ndarray
    other_cycles: np.ndarray
    ddr_bytes: dict[float, np.ndarray]
    fused_cycles: float  # activations fused into a MAC op: no fixed overhead
    overhead_ops: int  # ops that pay the fixed overhead
    hz: float = 1e9
    op_types: dict[str, int] = field(default_factory=dict)
    weight: float = 1.0  # the model's weight in the fit's mean square error

    def latency(self, grid: Grid) -> np.ndarray:
        """Seconds at every grid point, shape ``grid.shape``."""
        eff = grid.values("conv_efficiency")
        over = grid.values("bpu_op_overhead_cycles")
        bw = grid.values("ddr_bandwidth_bytes_per_s")
        out = np.empty(grid.shape)
        compute = self.mac_cycles[None, :] / eff[:, None] + self.other_cycles[None, :]  # (E, ops)
        for k, size in enumerate(grid.bpu_onchip_tensor_bytes):
            memory = self.ddr_bytes[size][None, :] * self.hz / bw[:, None]  # (B, ops)
            cycles = np.maximum(compute[:, None, :], memory[None, :, :]).sum(axis=2)  # (E, B)
            total = cycles[:, None, :] + self.fused_cycles + over[None, :, None] * self.overhead_ops  # (E, O, B)
            out[..., k] = self.fixed_s + total / self.hz
        return out

    def at(self, constants: Mapping[str, float]) -> float:
        """Seconds at one point (its on-chip size must be one of the features')."""
        point = Grid(*([(float(constants[n]),) for n in CONSTANTS]))
        return float(self.latency(point).ravel()[0])


def features(
    name: str, model: ir.Model, measured_s: float, hw: Hardware, dtype: str, grid: Grid, check: bool = True
) -> Features:
    """Cost ``model`` once per on-chip size of ``grid`` and split the BPU ops' cycles into what
    each fitted constant scales; with ``check``, the split reproduces the cost model at ``hw``."""
    from edgec.backends.x5.cost import CostModel

    ref = {"conv_efficiency": 1.0, "bpu_op_overhead_cycles": 0.0, "ddr_bandwidth_bytes_per_s": 1e10}
    ddr: dict[float, np.ndarray] = {}
    sizes = set(grid.bpu_onchip_tensor_bytes) | {float(hw["bpu_onchip_tensor_bytes"])}
    for size in sorted(sizes):
        est = CostModel(hardware_with(hw, {**ref, "bpu_onchip_tensor_bytes": size}), dtype).estimate(model)
        ops = [o for o in est.ops_on("bpu") if o.bound not in ("free", "fused")]
        ddr[size] = np.array([o.memory_s * ref["ddr_bandwidth_bytes_per_s"] for o in ops])
    hz = float(hw.bpu_hz)
    mac = np.array([o.compute_s * hz if o.op_class in MAC_CLASSES else 0.0 for o in ops])
    other = np.array([0.0 if o.op_class in MAC_CLASSES else o.compute_s * hz for o in ops])
    fused = sum(o.cycles for o in est.ops_on("bpu") if o.bound == "fused")
    fixed = est.latency_s - est.bpu_s
    types: dict[str, int] = {}
    for o in est.ops_on("bpu"):
        if o.bound != "free":
            types[o.op_type] = types.get(o.op_type, 0) + 1
    result = Features(name, measured_s, fixed, mac, other, ddr, fused, len(ops), hz, types)
    if check:
        full = CostModel(hw, dtype).estimate(model).latency_s
        fast = result.at(constants_of(hw))
        if not math.isclose(full, fast, rel_tol=1e-9):
            raise AssertionError(f"{name}: the fit's latency {fast} differs from the cost model's {full}")
    return result


# fitting --------------------------------------------------------------------------------
def _log_errors(models: Sequence[Features], grid: Grid) -> np.ndarray:
    return np.stack([np.log(m.latency(grid) / m.measured_s) for m in models])


def _prior(grid: Grid) -> np.ndarray:
    """Squared normalised distance of each grid point from the grid's middle (log scale)."""
    total = np.zeros(grid.shape)
    for axis, name in enumerate(CONSTANTS):
        v = np.log(grid.values(name))
        d = ((v - v.mean()) / (v.max() - v.min() or 1.0)) ** 2
        shape = [1] * len(CONSTANTS)
        shape[axis] = len(v)
        total = total + d.reshape(shape)
    return total


def _objective(errors: np.ndarray, grid: Grid, weights: np.ndarray) -> np.ndarray:
    w = weights.reshape((-1,) + (1,) * len(CONSTANTS)) / weights.sum()
    return np.sqrt(np.sum(w * errors**2, axis=0)) + PRIOR_WEIGHT * _prior(grid)


def _weights(models: Sequence[Features]) -> np.ndarray:
    return np.array([m.weight for m in models], dtype=float)


def _point(grid: Grid, index: tuple[int, ...]) -> dict[str, float]:
    return {name: float(grid.values(name)[i]) for name, i in zip(CONSTANTS, index, strict=True)}


@dataclass(frozen=True)
class Fit:
    constants: dict[str, float]
    rms_log_error: float
    errors_pct: dict[str, float]  # per model, estimate vs measured


def fit(models: Sequence[Features], grid: Grid, errors: np.ndarray | None = None) -> Fit:
    """The grid point that fits ``models`` best, and each model's error there."""
    errors = _log_errors(models, grid) if errors is None else errors
    objective = _objective(errors, grid, _weights(models))
    index = np.unravel_index(int(np.argmin(objective)), grid.shape)
    rms = float(np.sqrt(np.mean(errors[(slice(None), *index)] ** 2)))
    pct = {m.name: 100 * float(np.expm1(errors[(i, *index)])) for i, m in enumerate(models)}
    return Fit(_point(grid, index), rms, pct)


@dataclass(frozen=True)
class LeaveOneOut:
    errors_pct: dict[str, float]  # each model predicted by the constants fitted to the others
    constants: dict[str, dict[str, float]]  # the constants each fold chose

    @property
    def median_abs_pct(self) -> float:
        return float(np.median([abs(e) for e in self.errors_pct.values()]))

    @property
    def worst_abs_pct(self) -> float:
        return max(abs(e) for e in self.errors_pct.values())


def leave_one_out(models: Sequence[Features], grid: Grid, errors: np.ndarray | None = None) -> LeaveOneOut:
    errors = _log_errors(models, grid) if errors is None else errors
    pct, chosen = {}, {}
    for i, held in enumerate(models):
        rest = [j for j in range(len(models)) if j != i]
        weights = _weights([models[j] for j in rest])
        index = np.unravel_index(int(np.argmin(_objective(errors[rest], grid, weights))), grid.shape)
        pct[held.name] = 100 * float(np.expm1(errors[(i, *index)]))
        chosen[held.name] = _point(grid, index)
    return LeaveOneOut(pct, chosen)


def _pinned(grid: Grid, name: str, value: float) -> Grid:
    return Grid(**{n: ((value,) if n == name else getattr(grid, n)) for n in CONSTANTS})


@dataclass(frozen=True)
class Sensitivity:
    constant: str
    fitted: float
    low: float  # the range the constant can be pinned to with the LOO worst error within +points
    high: float
    low_is_grid_edge: bool
    high_is_grid_edge: bool


def sensitivity(models: Sequence[Features], grid: Grid, fitted: Mapping[str, float], points: float = 5.0):
    """Per constant: pinned at each grid value (the others refitted in every fold), the range
    around its fitted value where the leave-one-out worst error stays within ``points`` of
    the unpinned procedure's."""
    limit = leave_one_out(models, grid).worst_abs_pct + points
    result = []
    for name in CONSTANTS:
        values = grid.values(name)
        ok = [leave_one_out(models, _pinned(grid, name, float(v))).worst_abs_pct <= limit for v in values]
        centre = int(np.argmin(np.abs(values - fitted[name])))
        lo = hi = centre
        while lo > 0 and ok[lo - 1]:
            lo -= 1
        while hi < len(values) - 1 and ok[hi + 1]:
            hi += 1
        result.append(
            Sensitivity(name, fitted[name], float(values[lo]), float(values[hi]), lo == 0, hi == len(values) - 1)
        )
    return result
