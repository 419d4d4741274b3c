"""``torchmsk inspect MODEL``: what torchmsk read from a model file, and what it left out."""
from __future__ import annotations

import json
import math


def add_parser(sub) -> None:
    p = sub.add_parser("inspect", help="list a model's bodies, joints, coordinates, muscles",
                       description=__doc__)
    p.add_argument("model", help="OpenSim .osim model (path or data key)")
    p.add_argument("--skip", action="append", default=[], metavar="TAG",
                   help="leave out model elements with this tag instead of failing")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(run=run)


def summary(model) -> dict:
    spec = model.spec
    joint_of = {j.child.body: j for j in spec.joints}
    return {
        "name": spec.name, "file": spec.file, "mass": model.total_mass, "gravity": list(spec.gravity),
        "bodies": [{"name": b.name, "mass": b.mass, "mass_center": list(b.mass_center),
                    "parent": joint_of[b.name].parent.body, "joint": joint_of[b.name].name,
                    "wrap_objects": [w.name for w in b.wrap_objects], "meshes": len(b.meshes)}
                   for b in spec.bodies],
        "joints": [{"name": j.name, "type": j.type, "parent": j.parent.body, "child": j.child.body,
                    "coordinates": j.coordinates} for j in spec.joints],
        "coordinates": [{"name": c.name, "joint": c.joint, "motion_type": c.motion_type,
                         "default": c.default_value, "range": list(c.range), "locked": c.locked,
                         "clamped": c.clamped} for c in spec.coordinates],
        "couplers": [{"name": c.name, "dependent": c.dependent, "independent": c.independent}
                     for c in spec.couplers],
        "muscles": [{"name": m.name, "type": m.type, "max_isometric_force": m.max_isometric_force,
                     "optimal_fiber_length": m.optimal_fiber_length,
                     "tendon_slack_length": m.tendon_slack_length,
                     "path_points": {k: sum(p.kind == k for p in m.path) for k in ("fixed", "conditional", "moving")},
                     "wraps": [w.wrap_object for w in m.wraps]} for m in spec.muscles],
        "actuators": [{"name": a.name, "type": a.type} for a in spec.actuators],
        "markers": len(spec.markers), "ignored": spec.ignored, "skipped": spec.skipped,
    }


def _range(r) -> str:
    def f(x):
        return "inf" if math.isinf(x) else f"{x:.4g}"
    return f"[{f(r[0])}, {f(r[1])}]"


def run(args) -> int:
    from ..model.model import load_model
    model = load_model(args.model, skip=args.skip)
    s = summary(model)
    if args.json:
        print(json.dumps(s, indent=1))
        return 0
    print(f"model {s['name']!r} from {s['file']}")
    print(f"  mass {s['mass']:.3f} kg, gravity {s['gravity']}")
    print(f"\nbodies ({len(s['bodies'])}):")
    for b in s["bodies"]:
        wraps = f", wraps {b['wrap_objects']}" if b["wrap_objects"] else ""
        print(f"  {b['name']:<16} {b['mass']:8.4f} kg  joint {b['joint']} (parent {b['parent']}){wraps}")
    print(f"\ncoordinates ({len(s['coordinates'])}):")
    for c in s["coordinates"]:
        flags = " ".join(x for x, on in (("locked", c["locked"]), ("clamped", c["clamped"])) if on)
        print(f"  {c['name']:<22} {c['motion_type']:<13} joint {c['joint']:<18} range "
              f"{_range(c['range'])} default {c['default']:.4g} {flags}")
    for c in s["couplers"]:
        print(f"  coupler {c['name']}: {c['dependent']} follows {c['independent']}")
    print(f"\nmuscles ({len(s['muscles'])}):")
    for m in s["muscles"]:
        pts = m["path_points"]
        wraps = f" wraps {m['wraps']}" if m["wraps"] else ""
        print(f"  {m['name']:<14} {m['type']:<28} F0 {m['max_isometric_force']:7.1f} N  l0 "
              f"{m['optimal_fiber_length']:.4f}  lTS {m['tendon_slack_length']:.4f}  points "
              f"{pts['fixed']}+{pts['conditional']}c+{pts['moving']}m{wraps}")
    if s["actuators"]:
        print(f"\nother actuators ({len(s['actuators'])}): " +
              ", ".join(f"{a['name']} ({a['type']})" for a in s["actuators"]))
    print(f"\nmarkers: {s['markers']}")
    print("\nread but not used: " + ("; ".join(s["ignored"]) if s["ignored"] else "nothing"))
    print("skipped at your request: " + ("; ".join(s["skipped"]) if s["skipped"] else "nothing"))
    return 0
