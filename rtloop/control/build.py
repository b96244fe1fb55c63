"""Controllers from a rig file's ``[controller]`` section."""

from __future__ import annotations

from rtloop.config import ControllerConfig
from rtloop.control.base import Controller
from rtloop.control.mrac import FeedforwardController, MracController, MracSettings
from rtloop.control.pid import PidController, PidSettings
from rtloop.hysteresis.model import HysteresisModel


def mrac_settings(cfg: ControllerConfig, period_s: float, u_min_v: float, u_max_v: float) -> MracSettings:
    """The MRAC/feedforward settings of a ``[controller]`` section."""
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
    )


def build_controller(
    cfg: ControllerConfig, model: HysteresisModel | None, period_s: float, u_min_v: float, u_max_v: float
) -> Controller:
    """The controller ``cfg.kind`` names; ``model`` is required for ``mrac`` and ``feedforward``."""
    if cfg.kind == "pid":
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
    settings = mrac_settings(cfg, period_s, u_min_v, u_max_v)
    if cfg.kind == "feedforward":
        return FeedforwardController(model, settings)
    return MracController(model, settings)
