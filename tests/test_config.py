"""The typed run configuration (torchmsk.pipeline.config): every bad value is refused with its
dotted key before any work starts (through ``torchmsk convert`` too: no motion, no history, no
checkpoint written); names are checked against the loaded model; defaults come from the YAML
files only; the config hash ignores keys at their defaults and keys that do not define the
result."""
from __future__ import annotations

import math
import shutil
from pathlib import Path

import pytest
import yaml

from torchmsk import pipeline
from torchmsk.cli.main import main
from torchmsk.data import config_dir
from torchmsk.errors import ConfigError
from torchmsk.pipeline.config import config_changes, config_hash, parse_config, parse_effects, shipped_defaults

NAN = float("nan")

BAD = [   # (partial config, the start of the message)
    ({"effect": {"name": "injury", "strength": -1}}, "effect.strength=-1: must be in [0, 1]"),
    ({"effect": {"name": "injury", "strength": NAN}}, "effect.strength=nan: must be a finite number"),
    ({"effect": {"name": "injury", "strength": "a lot"}}, "effect.strength='a lot': must be a number"),
    ({"effect": {"name": "injury", "side": "middle"}}, "effect.side=\"middle\": choose one of right, left, null"),
    ({"effect": {"name": "injury", "pattern": "(soleus"}}, "effect.pattern='(soleus': not a regular expression"),
    ({"effect": {"name": "injury", "strenght": 0.2}}, "effect has no key(s) ['strenght']"),
    ({"effect": {"name": "slope", "angle_deg": 95}}, "effect.angle_deg=95: must be in (-89, 89)"),
    ({"effect": {"name": "slope", "direction": [1, 0]}}, "effect.direction=[1, 0]: must be 3 numbers"),
    ({"effect": {"name": "slope", "direction": [1, 0, math.inf]}}, "effect.direction[2]=inf: must be a finite"),
    ({"effect": {"name": "gravity", "vector": [0, NAN, 0]}}, "effect.vector[1]=nan: must be a finite number"),
    ({"effect": {"name": "spring", "stiffness": -5}}, "effect.stiffness=-5: must be >= 0"),
    ({"effect": {"name": "spring", "anchor": "above"}}, "effect.anchor='above': give [x, y, z]"),
    ({"effect": {"name": "fatigue", "repetitions": 0}}, "effect.repetitions=0: must be >= 1"),
    ({"effect": {"name": "fatigue", "repetitions": 2.5}}, "effect.repetitions=2.5: must be a whole number"),
    ({"effect": {"name": "fatigue", "save": [0, 3]}}, "effect.save=[0, 3]: repetitions count from 1"),
    ({"effect": {"name": "fatigue", "rest": -1}}, "effect.rest=-1: must be >= 0"),
    ({"effect": {"name": "fatigue", "model": "giatt"}}, "effect.model=\"giatt\": choose one of giat, 3cc-r"),
    ({"effect": {"name": "injury", "with": [{"name": "slope", "angle_deg": NAN}]}},
     "effect.with[0].angle_deg=nan: must be a finite number"),
    ({"effect": {"name": "injury", "with": [{"name": "fatigue"}, {"name": "fatigue"}]}},
     "effect: only one fatigue effect"),
    ({"effect": {"name": "limp"}}, "effect.name='limp'; the effects are none, fatigue, gravity, injury"),
    ({"optim": {"lm_steps": -1}}, "optim.lm_steps=-1: must be >= 0"),
    ({"optim": {"lm_steps": 2.5}}, "optim.lm_steps=2.5: must be a whole number"),
    ({"optim": {"adam_lr": 0}}, "optim.adam_lr=0: must be > 0"),
    ({"optim": {"tracking_weight": NAN}}, "optim.tracking_weight=nan: must be a finite number"),
    ({"optim": {"target_inside": 1.5}}, "optim.target_inside=1.5: must be in [0, 1]"),
    ({"optim": {"free_end_time": "yes"}}, "optim.free_end_time=\"yes\": must be true or false"),
    ({"optim": {"knot_spacing": 0}}, "optim.knot_spacing=0: must be > 0"),
    ({"optim": {"effect_stages": 0}}, "optim.effect_stages=0: must be >= 1"),
    ({"optim": {"checkpoint_every": -1}}, "optim.checkpoint_every=-1: must be >= 0"),
    ({"optim": {"paths": "splines"}}, "optim.paths=\"splines\": choose one of exact, polynomial"),
    ({"optim": {"effect": {"lm_steps": -3}}}, "optim.effect.lm_steps=-3: must be >= 0"),
    ({"optim": {"repetition": {"lm_stepz": 3}}}, "optim.repetition has no key(s) ['lm_stepz']"),
    ({"optim": {"effect_contact": {"heel_stance_fraction": 2}}},
     "optim.effect_contact.heel_stance_fraction=2: must be in [0, 1]"),
    ({"optim": {"effect_contact": {"stance_shortening": []}}},
     "optim.effect_contact.stance_shortening=[]: must be a non-empty list of seconds"),
    ({"optim": {"effect_contact": {"stance_shortening": [0.0, -0.01]}}},
     "optim.effect_contact.stance_shortening[1]=-0.01: must be >= 0"),
    ({"optim": {"effect_contact": {"stance_shortening": [0.02, 0.02]}}},
     "optim.effect_contact.stance_shortening=[0.02, 0.02]: candidates must be distinct"),
    ({"optim": {"effect_contact": {"stance_side": "both"}}}, "optim.effect_contact.stance_side=\"both\": choose one of right, left"),
    ({"contact": {"margin": NAN}}, "contact.margin=nan: must be a finite number"),
    ({"contact": {"split": "half"}}, "contact.split=\"half\": choose one of zmp, com"),
    ({"contact": {"ground_height": "floor"}}, "contact.ground_height='floor': must be a number"),
    ({"motion": {"fps": 0}}, "motion.fps=0: must be > 0"),
    ({"motion": {"start": 2.0, "end": 1.0}}, "motion.start=2, motion.end=1: start must be before end"),
    ({"motion": {"bvh": "x.bvh"}}, "motion.file="),
    ({"motion": {"file": None, "bvh": "x.bvh", "map": None}}, "motion.map=null: motion.bvh needs a BVH map"),
    ({"model": {"muscle": {"family": "hill1938"}}}, "model.muscle.family=\"hill1938\": choose one of"),
    ({"model": {"muscle": {"pasive": False}}}, "model.muscle has no key(s) ['pasive']"),
    ({"dtype": "float16"}, "dtype=\"float16\": choose one of float64, float32"),
    ({"threads": 0}, "threads=0: must be >= 1"),
    ({"resume": "yes"}, "resume=\"yes\": must be true or false"),
    ({"optimm": {}}, "the config has no top-level key(s) ['optimm']"),
]


@pytest.mark.parametrize("cfg, message", BAD, ids=[m.split(":")[0][:40] for _, m in BAD])
def test_bad_value_names_its_key(cfg, message):
    with pytest.raises(ConfigError) as e:
        parse_config(cfg)
    assert str(e.value).startswith(message), str(e.value)


def test_good_values_pass_and_partial_configs_take_the_shipped_defaults():
    cfg = parse_config({"effect": {"name": "injury", "strength": 0.5, "with": [{"name": "slope"}]},
                        "optim": {"lm_steps": 3, "effect": {"lm_steps": 2}}})
    assert [e.name for e in cfg.effects] == ["injury", "slope"]
    assert cfg.effects[0].strength == 0.5 and cfg.effects[0].side == "right"     # injury.yaml
    assert cfg.effects[1].angle_deg == 30.0                                      # slope.yaml
    assert cfg.optim.settings.lm_steps == 3 and cfg.optim.effect.lm_steps == 2
    assert cfg.optim.repetition.lm_steps == 15                                   # default.yaml's override
    assert cfg.optim.effect.tracking_weight == cfg.optim.settings.tracking_weight  # null: inherited
    assert cfg.contact.ground_height is None and cfg.motion.end == 2.5


def test_defaults_live_in_the_yaml_files_only(tmp_path, monkeypatch):
    """The parsed defaults are the YAML's (spring stiffness, fatigue save, effect_contact): edit a
    copy of configs/ and the parsed values follow; the records themselves have no defaults."""
    import dataclasses

    from torchmsk.pipeline.config import OptimConfig, RunConfig
    from torchmsk.optim.converter import ConvertSettings
    from torchmsk.effects import Spring, Fatigue
    for cls in (RunConfig, OptimConfig, ConvertSettings, Spring, Fatigue):
        assert all(f.default is dataclasses.MISSING for f in dataclasses.fields(cls)), cls
    spring = yaml.safe_load((config_dir() / "effect" / "spring.yaml").read_text())
    fatigue = yaml.safe_load((config_dir() / "effect" / "fatigue.yaml").read_text())
    assert parse_effects({"name": "spring"})[0].stiffness == spring["stiffness"]
    assert list(parse_effects({"name": "fatigue"})[0].save) == fatigue["save"]
    copy = tmp_path / "configs"
    shutil.copytree(config_dir(), copy)
    (copy / "effect" / "spring.yaml").write_text(
        (copy / "effect" / "spring.yaml").read_text().replace(f"stiffness: {spring['stiffness']}", "stiffness: 123.0"))
    optim = (copy / "optim" / "default.yaml").read_text()
    (copy / "optim" / "default.yaml").write_text(optim.replace("heel_stance_fraction: 1.0", "heel_stance_fraction: 0.5"))
    monkeypatch.setenv("TORCHMSK_CONFIGS", str(copy))
    assert parse_effects({"name": "spring"})[0].stiffness == 123.0
    assert parse_config({}).optim.effect_contact.heel_stance_fraction == 0.5


def test_config_hash_ignores_defaults_and_run_only_keys():
    """Keys spelled out at their defaults (the whole shipped config, an effect's own YAML values)
    hash like a config that leaves them out; threads, resume, progress, the checkpoint interval
    and render do not define the result; every result-defining change changes the hash."""
    base = config_hash(parse_config({}))
    assert config_hash(parse_config(shipped_defaults())) == base
    assert config_changes(parse_config(shipped_defaults())) == {}
    run_only = {"threads": 3, "resume": False, "render": {"enabled": True},
                "optim": {"progress": False, "checkpoint_every": 1}}
    assert config_hash(parse_config(run_only)) == base
    injury = yaml.safe_load((config_dir() / "effect" / "injury.yaml").read_text())
    assert (config_hash(parse_config({"effect": {"name": "injury"}}))
            == config_hash(parse_config({"effect": injury})))
    changed = [{"optim": {"lm_steps": 59}}, {"optim": {"effect": {"lm_steps": 3}}}, {"contact": {"margin": 0.03}},
               {"motion": {"end": 2.0}}, {"effect": {"name": "injury"}}, {"effect": {"name": "injury", "strength": 0.3}},
               {"dtype": "float32"}, {"optim": {"effect_contact": {"extension_points": "all"}}}]
    hashes = {config_hash(parse_config(c)) for c in changed}
    assert len(hashes) == len(changed) and base not in hashes
    assert config_changes(parse_config({"optim": {"lm_steps": 59}})) == {"optim.lm_steps": 59,
                                                                          "optim.effect.lm_steps": 59}


@pytest.fixture
def data_env(data_root, monkeypatch):
    monkeypatch.setenv("TORCHMSK_DATA", str(data_root))
    return data_root


def _cli(tmp_path, *overrides) -> tuple[int, Path]:
    out = tmp_path / "run"
    rc = main(["convert", f"hydra.run.dir={out}", "threads=1", "optim.progress=false", *overrides])
    return rc, out


def _nothing_computed(out: Path) -> bool:
    return not any((out / f).exists() for f in ("motion_captured.mot", "history.csv", "checkpoint.pt", "report.json"))


@pytest.mark.parametrize("overrides, message", [
    (["effect=injury", "effect.strength=-1"], "effect.strength=-1: must be in [0, 1]"),
    (["effect=injury", "effect.strength=nan"], "effect.strength=nan: must be a finite number"),
    (["effect=slope", "effect.angle_deg=90"], "effect.angle_deg=90: must be in (-89, 89)"),
    (["effect=fatigue", "effect.repetitions=0"], "effect.repetitions=0: must be >= 1"),
    (["optim.lm_steps=-1"], "optim.lm_steps=-1: must be >= 0"),
    (["effect=injury", "effect.muscles=[soleus_x]", "effect.side=null"], "effect: no muscle named 'soleus_x'"),
    (["effect=spring", "effect.body=talus_x"], "effect.body='talus_x': the model has no such body"),
    (["effect=limp_slope", "effect.with=[{name: spring, body: foot}]"], "effect.with[0].body='foot': the model has"),
])
def test_torchmsk_convert_refuses_before_any_work(data_env, tmp_path, capsys, overrides, message):
    """Through the command line: exit status 1, the key in the one-line message, and nothing
    computed (no captured motion, history, checkpoint or report written) — names are checked
    right after the model loads."""
    rc, out = _cli(tmp_path, *overrides)
    assert rc == 1
    assert message in capsys.readouterr().err
    assert _nothing_computed(out)


def test_run_takes_a_plain_mapping(data_env, tmp_path):
    """pipeline.run with a plain dict (scripts, tests): a bad value fails the same way, before the
    run directory gets any output."""
    with pytest.raises(ConfigError, match=r"^optim\.lm_steps=nan"):
        pipeline.run({"optim": {"lm_steps": NAN}}, tmp_path / "plain")
    assert not (tmp_path / "plain").exists()
