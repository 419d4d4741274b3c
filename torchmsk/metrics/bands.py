"""Naturalness bands: the literature's by kind of motion (:data:`BANDS`), which
:func:`torchmsk.metrics.naturalness.naturalness` puts beside each measure, and the issue's "done
when" bands of the four paper experiments (:data:`EXPERIMENT_BANDS`), which :func:`check_bands`
evaluates on the measures' dicts (no tensors).

Sources of the literature bands (issue #16): Scurr & Hall 2009 (instep kick), Rábago, Whitehead &
Wilken 2016 (PLoS ONE e0166815; uphill walking at 5°).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

from ..errors import ConfigError

__all__ = ["BANDS", "EXPERIMENT_BANDS", "EXPERIMENT_KIND", "FEASIBLE", "check_bands", "is_feasible"]

_SIDES = ("r", "l")                 # OpenSim's side suffixes: right, left

# literature bands by kind of motion: measure -> ([lo, hi], source)
BANDS: dict[str, dict[str, tuple[list[float], str]]] = {
    "kick": {
        "support_knee_flexion_at_contact_deg": (
            [39.0, 45.0], "Scurr & Hall 2009, instep kick: support knee flexion at ball contact (group means, SD 8-11 deg)"),
        "kicking_knee_flexion_at_contact_deg": (
            [16.0, 24.0], "Scurr & Hall 2009, instep kick: kicking knee flexion at ball contact (group means)"),
        "kick_foot_peak_speed_m_s": ([11.0, 14.0], "Scurr & Hall 2009: kicking-foot speed of young players"),
    },
    "uphill": {
        "torso_forward_lean_mean_deg": (
            [7.7, 12.6], "Rabago, Whitehead & Wilken 2016 (PLoS ONE e0166815): thorax forward lean, 5 deg uphill, able-bodied"),
        "lumbar_extension_range_deg": (
            [2.9, 5.1], "Rabago et al. 2016: trunk relative to pelvis range 4.0 +- 1.1 deg, 5 deg uphill"),
    },
    "walk": {},
}


# ---- the "done when" bands of the paper experiments ------------------------------------------
# feasible: τ_ext RMS and balance RMS (N·m) at most, ZMP-inside share of the frames at least
FEASIBLE = {"tau_ext_rms": 1.0, "balance_rms": 1.0, "zmp_inside_fraction": 0.99}


def is_feasible(report: Mapping) -> bool:
    """A conversion's report (``tau_ext_rms``, ``balance_rms``, ``zmp_inside_fraction``) within :data:`FEASIBLE`."""
    return (report["tau_ext_rms"] <= FEASIBLE["tau_ext_rms"] and report["balance_rms"] <= FEASIBLE["balance_rms"]
            and report["zmp_inside_fraction"] >= FEASIBLE["zmp_inside_fraction"])


EXPERIMENT_KIND = {"slope30": "uphill", "limp": "walk", "spring_kick": "kick", "fatigue_kick": "kick"}
EXPERIMENT_BANDS = {
    "slope30": "lumbar extension within 20 deg of its captured mean; torso within 45 deg of vertical; "
               "peak hip flexion <= 100 deg; no coordinate on its model limit for more than 10 % of the frames",
    "limp": "stance asymmetry >= 5 pp more than the base conversion's; the right knee's peak swing flexion "
            "below the base's; lumbar extension and torso lean within 10 deg of the base, frame by frame",
    "spring_kick": "support-knee flexion at ball contact within 10 deg of the captured kick's (and <= 60 deg "
                   "if the capture allows it); joints other than the kicking leg's within 10 deg RMS of the base",
    "fatigue_kick": "support-knee flexion at ball contact within 10 deg of the captured kick's (and <= 60 deg "
                    "if the capture allows it); kick height and kicking-foot speed lower at the last repetition "
                    "than at the first",
}


def _value(metrics: Mapping, name: str, where: str):
    if name not in metrics:
        raise ConfigError(f"check_bands: {where} has no measure {name!r} (compute it with naturalness())")
    return metrics[name]["value"]


def _row(name, value, lo, hi) -> tuple:
    ok = value is not None and (lo is None or value >= lo) and (hi is None or value <= hi)
    return (name, value, (lo, hi), bool(ok))


def check_bands(metrics: Mapping, experiment: str, *, base: Mapping | None = None,
                captured: Mapping | None = None, repetitions: Sequence[Mapping] | None = None) -> list[tuple]:
    """The issue's naturalness bands for ``experiment`` (:data:`EXPERIMENT_BANDS`).

    Args:
        metrics: :func:`naturalness` of the converted motion (for the limp and the spring computed
            with ``reference_q`` = the base conversion, for the slope with the captured motion).
        experiment: ``slope30``, ``limp``, ``spring_kick`` or ``fatigue_kick``.
        base: naturalness of the base (retargeted) conversion — the limp's relative bands.
        captured: naturalness of the captured motion — the kicks' support knee.
        repetitions: the fatigue's naturalness per repetition, in order (the last is ``metrics``).
    Returns:
        ``[(name, value, (lo, hi), ok)]``; ``lo``/``hi`` None where the band is open; a measure the
        model lacks has value None and is not ok.
    """
    rows = []
    if experiment == "slope30":
        rows.append(_row("lumbar_extension_from_reference_mean_max_deg",
                         _value(metrics, "lumbar_extension_from_reference_mean_max_deg", "metrics"), None, 20.0))
        rows.append(_row("torso_tilt_max_deg", _value(metrics, "torso_tilt_max_deg", "metrics"), None, 45.0))
        for s in _SIDES:
            rows.append(_row(f"hip_flexion_{s}_peak_deg", _value(metrics, f"hip_flexion_{s}_peak_deg", "metrics"), None, 100.0))
        rows.append(_row("at_limit_fraction_max", _value(metrics, "at_limit_fraction_max", "metrics"), None, 0.10))
    elif experiment == "limp":
        if base is None:
            raise ConfigError("check_bands('limp') needs base= (the base conversion's naturalness)")
        a, b = _value(metrics, "stance_asymmetry_pp", "metrics"), _value(base, "stance_asymmetry_pp", "base")
        rows.append(_row("stance_asymmetry_pp: abs(limp) - abs(base)", None if None in (a, b) else abs(a) - abs(b), 5.0, None))
        a = _value(metrics, "knee_flexion_r_swing_peak_deg", "metrics")
        b = _value(base, "knee_flexion_r_swing_peak_deg", "base")
        rows.append(_row("knee_flexion_r_swing_peak_deg: limp - base", None if None in (a, b) else a - b, None, 0.0))
        rows.append(_row("lumbar_extension_vs_reference_max_deg",
                         _value(metrics, "lumbar_extension_vs_reference_max_deg", "metrics"), None, 10.0))
        rows.append(_row("torso_forward_lean_vs_reference_max_deg",
                         _value(metrics, "torso_forward_lean_vs_reference_max_deg", "metrics"), None, 10.0))
    elif experiment in ("spring_kick", "fatigue_kick"):
        if captured is None:
            raise ConfigError(f"check_bands({experiment!r}) needs captured= (the captured kick's naturalness)")
        name = "support_knee_flexion_at_contact_deg"
        a, c = _value(metrics, name, "metrics"), _value(captured, name, "captured")
        rows.append(_row(f"{name}: converted - captured", None if None in (a, c) else a - c, -10.0, 10.0))
        if c is not None and c - 10.0 <= 60.0:     # the capture allows it: a value within 10 deg can be <= 60
            rows.append(_row(name, a, None, 60.0))
        if experiment == "spring_kick":
            rows.append(_row("non_kicking_joints_rms_vs_reference_max_deg",
                             _value(metrics, "non_kicking_joints_rms_vs_reference_max_deg", "metrics"), None, 10.0))
        else:
            if not repetitions or len(repetitions) < 2:
                raise ConfigError("check_bands('fatigue_kick') needs repetitions= (naturalness per repetition, >= 2)")
            for m in ("kick_height_m", "kick_foot_peak_speed_m_s"):
                first = _value(repetitions[0], m, "repetitions[0]")
                last = _value(repetitions[-1], m, "repetitions[-1]")
                rows.append(_row(f"{m}: last - first repetition", None if None in (first, last) else last - first,
                                 None, 0.0))
    else:
        raise ConfigError(f"check_bands: unknown experiment {experiment!r}; one of {sorted(EXPERIMENT_BANDS)}")
    return rows
