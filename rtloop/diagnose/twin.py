"""The digital twin the data is compared with, and its predictions.

``--twin`` names one of:

- a rig file (``*.toml``): its ``[plant]`` section as configured, with the noise and the converters'
  quantisation switched off (a twin predicts the expected reading; the data's own noise is the floor);
- a model file (``*.json``, ``rtloop identify``): a plant whose hysteresis is that CRPI-family model and
  which is ideal otherwise (:func:`ideal_plant`);
- ``pi``, ``rdpi`` or ``crpi``: such a plant with the model identified (:func:`rtloop.identify.fit.identify`)
  on the fitting part of the data only, as the paper's models (2), (4), (10): without the asymmetric output
  operator (``deadzones = 0``).

Every prediction is the plant's own batch simulation (:meth:`sim_backends.plant.Plant.simulate`) over the
replay of the recording on the fine grid (:mod:`rtloop.diagnose.replay`), plus the twin's zero (a
constant, µm: the sensor's zero, which calibration refits; 0 as configured).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from rtloop.diagnose.replay import Replay
from rtloop.errors import BadInputError
from rtloop.hysteresis import HysteresisModel
from rtloop.telemetry.tables import Trace
from sim_backends.config import CrpiParams, PlantConfig
from sim_backends.effects import noise_free

FloatArray = NDArray[np.float64]
TwinKind = Literal["rig", "model", "identified"]
MODEL_TWINS = ("pi", "rdpi", "crpi")

IDEAL_STIFFNESS_N_PER_UM = 1.0e4
"""k_s of an ideal twin: a model file predicts the measured x directly (``rtloop identify`` fits x, its
load branch included), so the stack's own elastic compliance 1/k_s, which the plant's mechanics (34) adds,
is made negligible (0.1 nm per N) instead of counting the load twice."""


@dataclass
class Twin:
    """A twin: its ``[plant]`` (noise off), the folder its model files are relative to, its zero (µm), what
    it was built from, and the CRPI-family model when its hysteresis is one."""

    config: PlantConfig
    base_dir: Path
    kind: TwinKind
    label: str
    zero_um: float = 0.0
    model: HysteresisModel | None = None
    notes: list[str] = field(default_factory=list)

    def predict(self, rep: Replay) -> FloatArray:
        """The twin's readings at the recorded samples of ``rep`` (µm)."""
        from sim_backends.plant import Plant

        res = Plant(self.config, self.base_dir).simulate(rep.t_s, rep.u_v, rep.q_n)
        return np.asarray(res["x_um"][rep.pick] + self.zero_um, dtype=float)

    def with_config(self, config: PlantConfig, zero_um: float, model: HysteresisModel | None) -> Twin:
        """The same twin with another configuration and zero (a calibrated or augmented one)."""
        return Twin(config, self.base_dir, self.kind, self.label, zero_um, model, list(self.notes))


def replay_zero_um(config: PlantConfig) -> float:
    """The zero of a twin replaying a recorded load: the load cell reads the preload, but the displacement
    sensor is zeroed under it (``[plant.load_actuator]``), while the replayed load enters the mechanics
    whole (x = z − F/k_s), so the twin reads preload/k_s (times the sensor's gain) too little (µm)."""
    la = config.load_actuator
    if not la.enabled or la.preload_n == 0.0:
        return 0.0
    gain = 1.0 + (config.sensor_gain_offset.gain_error if config.sensor_gain_offset.enabled else 0.0)
    return la.preload_n / config.mechanics.k_s_n_per_um * gain


def quiet(config: PlantConfig) -> PlantConfig:
    """``config`` with its noise and quantisation off (what a twin predicts is the expected reading)."""
    q = noise_free(config)
    sensor = q.sensor.model_copy(update={"resolution_um": 0.0, "load_resolution_n": 0.0})
    return q.model_copy(update={"sensor": sensor})


def ideal_plant(model: HysteresisModel) -> PlantConfig:
    """A plant whose hysteresis is ``model`` and which is ideal otherwise: rails at ±1000 V (beyond any
    recorded drive), a stiff stack (:data:`IDEAL_STIFFNESS_N_PER_UM`), an ideal sensor, no effect, no
    noise."""
    return PlantConfig.model_validate(
        {
            "amplifier": {"u_min_v": -1000.0, "u_max_v": 1000.0},
            "hysteresis": {"kind": "crpi", "parameters": model.to_dict()},
            "mechanics": {"k_s_n_per_um": IDEAL_STIFFNESS_N_PER_UM},
        }
    )


def twin_from_rig(path: Path) -> Twin:
    """The twin of a rig file's ``[plant]``."""
    from rtloop.config import load_rig
    from sim_backends.hysteresis import load_crpi

    rig = load_rig(path)
    cfg = quiet(rig.config.plant)
    model = load_crpi(cfg.hysteresis, rig.base_dir) if isinstance(cfg.hysteresis, CrpiParams) else None
    return Twin(cfg, rig.base_dir, "rig", f"{path} [plant] (noise and quantisation off)", model=model)


def twin_from_model(path: Path) -> Twin:
    """The ideal plant of a model file."""
    from rtloop.identify.modelfile import load_model

    model = load_model(path)
    return Twin(
        ideal_plant(model), path.parent, "model", f"{path} ({model.kind}) in an ideal plant", model=model
    )


def twin_identified(kind: str, traces: list[Trace], fit_masks: list[NDArray[np.bool_]]) -> Twin:
    """The ideal plant of a ``kind`` model identified on the fitting samples ``fit_masks``."""
    from rtloop.identify.fit import FitOptions, identify

    opts = FitOptions(kind=kind, deadzones=0)  # type: ignore[arg-type]
    res = identify(traces, None, opts, masks=fit_masks)
    label = f"{kind} ({res.model.n_operators} operators, no output operator) identified on the fitting part"
    tw = Twin(ideal_plant(res.model), Path.cwd(), "identified", label, model=res.model)
    tw.notes.append(
        "the twin was identified on the same data, so its weights and zero already absorb any gain and offset"
    )
    return tw


def make_twin(arg: str, traces: list[Trace], fit_masks: list[NDArray[np.bool_]]) -> Twin:
    """The twin ``--twin`` names (see the module docstring); bad input names ``--twin``."""
    if arg in MODEL_TWINS:
        return twin_identified(arg, traces, fit_masks)
    path = Path(arg).expanduser()
    suffix = path.suffix.lower()
    if suffix == ".toml":
        return twin_from_rig(path)
    if suffix == ".json":
        return twin_from_model(path)
    raise BadInputError(
        "--twin", arg, f"expected a rig file (.toml), a model file (.json) or one of {', '.join(MODEL_TWINS)}"
    )
