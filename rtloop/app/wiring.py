"""The pieces of a rig, built from its rig file: clock, driver context, driver, controller.

One recipe each, so ``rtloop run``, the benchmarks, tune, the virtual devices and the tests build a rig
the same way.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from drivers.base import DriverContext
from rtloop.config import ControllerConfig, Rig
from rtloop.errors import BadInputError

if TYPE_CHECKING:
    from drivers.base import Driver
    from rtloop.control.base import Controller
    from rtloop.control.mrac import MracSettings
    from rtloop.hysteresis.model import HysteresisModel
    from rtloop.runtime.clock import Clock


def build_clock(rig: Rig) -> Clock:
    """The loop's clock of ``[loop]``: real time (sleep, then spin ``spin_s``) or virtual."""
    from rtloop.runtime.clock import make_clock

    loop = rig.config.loop
    return make_clock(loop.clock, loop.spin_s, loop.min_sleep_s)


def driver_context(rig: Rig, now: Clock | None = None) -> DriverContext:
    """What the rig's driver may use besides its settings: the loop's clock (``now``; the monotonic clock
    when None), the rig file's folder and its ``[plant]`` (for the simulated and emulated back-ends)."""
    import time

    from sim_backends.virtual.plant_link import PlantRecipe

    plant = rig.config.plant
    return DriverContext(
        now=now.now_s if now is not None else time.monotonic,
        base_dir=rig.base_dir,
        plant=PlantRecipe(plant, rig.base_dir),
        seed=plant.seed,
    )


def build_driver(rig: Rig, clock: Clock) -> Driver:
    """The driver ``[driver] kind`` names, on the loop's clock (not opened)."""
    from drivers.registry import driver_class

    cls = driver_class(rig.config.driver.kind)  # load_rig has checked that the kind exists
    return cls(rig.driver_settings, driver_context(rig, clock))


def mrac_settings(
    cfg: ControllerConfig, period_s: float, u_min_v: float, u_max_v: float, reference_period: float = 0.0
) -> MracSettings:
    """The MRAC/feedforward settings of a ``[controller]`` section; ``reference_period`` (s) is the
    period of the rig's reference, which the repetitive correction learns over (0: not periodic)."""
    from rtloop.control.mrac import MracSettings

    rm = cfg.reference_model
    return MracSettings(
        preset=cfg.preset,
        k=cfg.k,
        s=cfg.s,
        k_s_n_per_um=cfg.k_s_n_per_um,
        mass_kg=cfg.mass_kg,
        damping_n_s_per_um=cfg.damping_n_s_per_um,
        lag_s=cfg.lag_s,
        lead=cfg.lead,
        inverse_rate=cfg.inverse_rate,
        xdot_tau_s=cfg.xdot_tau_s,
        reference_kind=rm.kind,
        num=list(rm.num),
        den=list(rm.den),
        period_s=period_s,
        u_min_v=u_min_v,
        u_max_v=u_max_v,
        load_compliance=None if cfg.load_compensation == "auto" else cfg.load_compensation == "compliance",
        delay_compensation=cfg.delay_compensation,
        delay_lag_s=cfg.delay_lag_s,
        delay_filter_s=cfg.delay_filter_s,
        delay_filter_taps=cfg.delay_filter_taps,
        repetitive_period_s=reference_period if cfg.repetitive == "reference" else 0.0,
        repetitive_gain=cfg.repetitive_gain,
        repetitive_max_um=cfg.repetitive_max_um,
    )


def controller_from(
    cfg: ControllerConfig,
    model: HysteresisModel | None,
    period_s: float,
    u_min_v: float,
    u_max_v: float,
    reference_period: float = 0.0,
) -> Controller:
    """The controller ``cfg.kind`` names; ``model`` is required for ``mrac`` and ``feedforward``;
    ``reference_period`` (s): the period of the rig's reference (0: not periodic)."""
    if cfg.kind == "pid":
        from rtloop.control.pid import PidController, PidSettings

        return PidController(
            PidSettings(
                kp_v_per_um=cfg.kp_v_per_um,
                ki_v_per_um_s=cfg.ki_v_per_um_s,
                kd_v_s_per_um=cfg.kd_v_s_per_um,
                d_filter_s=cfg.d_filter_s,
                bias_v=cfg.bias_v,
                u_min_v=u_min_v,
                u_max_v=u_max_v,
                period_s=period_s,
            )
        )
    if model is None:
        raise ValueError(f"controller kind {cfg.kind!r} needs a hysteresis model (controller.model)")
    from rtloop.control.mrac import FeedforwardController, MracController

    settings = mrac_settings(cfg, period_s, u_min_v, u_max_v, reference_period)
    if cfg.kind == "feedforward":
        return FeedforwardController(model, settings)
    return MracController(model, settings)


def build_controllers(rig: Rig) -> dict[str, Controller]:
    """The rig's controllers a live setting may switch between, the configured one first: with a
    hysteresis model mrac, feedforward and pid; without one pid alone."""
    from rtloop.identify.modelfile import load_model

    first = build_controller(rig)
    cfg = rig.config.controller
    out: dict[str, Controller] = {cfg.kind: first}
    model = load_model(rig.resolve(cfg.model)) if cfg.model else None
    safety = rig.config.safety
    for kind in ("mrac", "feedforward", "pid"):
        if kind in out or (model is None and kind != "pid"):
            continue
        try:
            out[kind] = controller_from(
                cfg.model_copy(update={"kind": kind}),
                model,
                rig.config.loop.period_s,
                safety.u_min_v,
                safety.u_max_v,
                rig.config.reference.repeat_s(),
            )
        except ValueError:
            continue  # a controller this rig's settings cannot make is not one to switch to
    return out


def build_controller(rig: Rig) -> Controller:
    """The controller ``[controller] kind`` names, with its hysteresis model file when it needs one."""
    from rtloop.identify.modelfile import load_model

    cfg = rig.config.controller
    source = str(rig.path) if rig.path is not None else "<defaults>"
    model = load_model(rig.resolve(cfg.model)) if cfg.model else None
    if model is None and cfg.kind in ("mrac", "feedforward"):
        raise BadInputError(
            source,
            "controller.model",
            f"controller {cfg.kind!r} needs a hysteresis model file (rtloop identify writes one), "
            "or choose controller.kind = 'pid'",
        )
    safety = rig.config.safety
    try:
        return controller_from(
            cfg,
            model,
            rig.config.loop.period_s,
            safety.u_min_v,
            safety.u_max_v,
            rig.config.reference.repeat_s(),
        )
    except ValueError as exc:
        raise BadInputError(source, "controller", str(exc)) from None
