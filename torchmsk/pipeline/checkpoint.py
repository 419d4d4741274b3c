"""``RUN_DIR/checkpoint.pt``: what an interrupted run needs to finish with the result an
uninterrupted one would have had.

It holds each finished conversion (its trajectory, history and report numbers), the fatigue
state after each repetition, and the conversion in progress (the converter's state every
``optim.checkpoint_every`` iterations and on SIGTERM/SIGINT: trajectory, optimiser state, damping,
best value, history, warm starts). It is written atomically (a temporary file, then a rename). A
run with a different configuration (:func:`~torchmsk.pipeline.config.config_hash`) is refused, naming
the keys that differ; an unreadable file is named in a warning, moved aside to
``checkpoint.pt.corrupt-<time>``, and the run starts afresh.

A finished conversion is restored by :func:`evaluate`, the same evaluation that ends a live
conversion (a fresh evaluation of its trajectory), so a resumed run reports the same numbers.
"""
from __future__ import annotations

import copy
import dataclasses
import logging
import os
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from ..atomic import atomic_path
from ..effects import Body, World
from ..errors import ConfigError
from ..optim.converter import EFFORT_REGULARIZATION, Conversion, ConvertSettings, MotionConverter, cpu_state
from ..optim.feasibility import Feasibility
from ..optim.trajectory import BSplineTrajectory
from .problem import Problem

__all__ = ["Task", "Checkpoint", "Interrupted", "evaluate", "no_steps", "FORMAT"]

log = logging.getLogger("torchmsk.convert")
FORMAT = 2        # checkpoint layout version


class Interrupted(KeyboardInterrupt):
    """The run was asked to stop (SIGTERM/SIGINT) and saved its state."""


@dataclass
class Task:
    """A conversion to do: the problem, the body and world it is converted for, the reference it
    tracks and the contact schedule it keeps."""
    problem: Problem
    body: Body
    world: World
    q_ref: torch.Tensor          # (T, n_q) the reference the weak pull tracks
    phases: torch.Tensor         # (T, K) contact of the contact points
    footprints: torch.Tensor     # (T, K, 3) where stance contact points stay
    knot_spacing: float          # s

    def converter(self, settings: ConvertSettings, paths=None) -> MotionConverter:
        p = self.problem
        feas = Feasibility(p.model, self.body.muscles, p.contact, gravity=self.world.gravity,
                           loads=self.world.loads, paths=paths, actuators=p.actuators,
                           regularization=EFFORT_REGULARIZATION if settings.effort_weight > 0 else 0.0)
        return MotionConverter(feas, settings)


def no_steps(settings: ConvertSettings) -> ConvertSettings:
    """The settings with every optimiser stage off: a conversion that only evaluates."""
    return dataclasses.replace(settings, adam_steps=0, lm_steps=0, lbfgs_steps=0, progress=False)


def evaluate(task: Task, settings: ConvertSettings, trajectory: BSplineTrajectory) -> Conversion:
    """The terms and metrics of ``trajectory`` for ``task`` on the exact muscle paths, from cold
    warm starts — how a live conversion ends and how a finished one is restored."""
    return task.converter(no_steps(settings)).convert(
        task.problem.times, task.q_ref, task.q_ref, task.phases, task.footprints,
        knot_spacing=task.knot_spacing, trajectory=trajectory)


class Checkpoint:
    """The run's checkpoint file (see the module). ``every``: iterations between saves of the
    conversion in progress (0: only finished stages and signals)."""

    def __init__(self, path: Path, config_hash: str, changes: dict, resume: bool, every: int):
        self.path, self.hash, self.every = Path(path), config_hash, int(every)
        self.state: dict = {"format": FORMAT, "config": config_hash, "changes": changes, "stages": {},
                            "partial": None}
        self.signal: int | None = None
        if resume and self.path.exists():
            state = self._read()
            if state is not None:
                if state.get("format") != FORMAT or state.get("config") != config_hash:
                    raise ConfigError(self._mismatch(state, changes))
                self.state = state
                partial = state.get("partial")
                log.info("resuming from %s (finished: %s%s)", self.path, ", ".join(state["stages"]) or "nothing",
                         f"; {partial['key']} at iteration {len(partial['state']['history'])}" if partial else "")

    def _read(self) -> dict | None:
        try:
            state = torch.load(self.path, weights_only=False, map_location="cpu")
            if not isinstance(state, dict) or "stages" not in state:
                raise ValueError("not a torchmsk checkpoint")
            return state
        except Exception as e:             # any unreadable file: a half-copied or foreign one
            aside = self.path.with_name(f"{self.path.name}.corrupt-{time.strftime('%Y%m%d-%H%M%S')}")
            os.replace(self.path, aside)
            log.warning("%s is unreadable (%s: %s); moved it to %s and starting afresh", self.path,
                        type(e).__name__, str(e).splitlines()[0][:200] if str(e) else "", aside.name)
            return None

    def _mismatch(self, state: dict, changes: dict) -> str:
        if state.get("format") != FORMAT:
            return (f"{self.path} was written by an older torchmsk (checkpoint format {state.get('format', 1)}, "
                    f"this one writes {FORMAT}) and cannot be resumed; run with resume=false or into another "
                    f"run directory")
        old = state.get("changes") or {}
        diff = sorted(k for k in set(old) | set(changes) if old.get(k, "(default)") != changes.get(k, "(default)"))
        said = ", ".join(f"{k}: {old.get(k, '(default)')} -> {changes.get(k, '(default)')}" for k in diff[:8])
        return (f"{self.path} was written by a run with a different configuration ({said or 'unknown keys'}); "
                f"use the same settings, another run directory, or resume=false")

    # ---- finished stages -------------------------------------------------------------------------
    def get(self, key: str):
        return self.state["stages"].get(key)

    def put(self, key: str, value) -> None:
        self.state["stages"][key] = value
        if self.state["partial"] is not None and self.state["partial"]["key"] == key:
            self.state["partial"] = None
        self._write()
        self.stop_if_asked()

    def finish(self, key: str, conv: Conversion, **extra) -> None:
        """A conversion is done: keep its trajectory, history and report numbers."""
        self.put(key, {"trajectory": cpu_state(conv.trajectory.state_dict()), "history": copy.deepcopy(conv.history),
                       "J_initial": conv.J_initial, "objective_initial": conv.objective_initial,
                       "iterations": conv.iterations, "wall_s": conv.wall_s, **extra})

    def restore(self, key: str, task: Task, settings: ConvertSettings, like: BSplineTrajectory) -> Conversion | None:
        """The finished conversion ``key`` (None if not finished), evaluated like a live one."""
        done = self.get(key)
        if done is None:
            return None
        traj = copy.deepcopy(like)
        traj.load_state_dict(done["trajectory"])
        conv = evaluate(task, settings, traj)
        conv.J_initial, conv.objective_initial = done["J_initial"], done["objective_initial"]
        conv.iterations, conv.wall_s, conv.history = done["iterations"], done["wall_s"], done["history"]
        return conv

    # ---- the conversion in progress --------------------------------------------------------------
    def partial(self, key: str) -> dict | None:
        p = self.state["partial"]
        return p["state"] if p is not None and p["key"] == key else None

    def progress(self, key: str):
        """The converter's ``checkpoint`` callback for conversion ``key``: keeps its state every
        ``every`` iterations, and at once (then stops the run) when a signal asked to stop."""
        count = [0]

        def offer(make_state) -> None:
            count[0] += 1
            if self.signal is not None or (self.every and count[0] % self.every == 0):
                self.state["partial"] = {"key": key, "state": make_state()}
                self._write()
                self.stop_if_asked()
        return offer

    def _write(self) -> None:
        with atomic_path(self.path) as tmp:
            torch.save(self.state, tmp)

    # ---- signals ---------------------------------------------------------------------------------
    def stop_if_asked(self) -> None:
        if self.signal is not None:
            raise Interrupted(f"stopped by signal {self.signal}; the state is saved in {self.path}: run the "
                              f"same command again to continue")

    def handle_signals(self):
        """A context manager: SIGTERM/SIGINT ask the run to stop at the next iteration, after saving
        (a second signal stops it at once)."""
        ckpt = self

        class _Handlers:
            def __enter__(self):
                self.old = {}
                if threading.current_thread() is threading.main_thread():
                    for sig in (signal.SIGTERM, signal.SIGINT):
                        self.old[sig] = signal.signal(sig, self.handle)
                return ckpt

            def handle(self, signum, frame):
                if ckpt.signal is not None:
                    raise KeyboardInterrupt(f"signal {signum}")
                ckpt.signal = signum
                log.warning("signal %d: saving the state at the end of this iteration (again: stop now)", signum)

            def __exit__(self, *exc):
                for sig, handler in self.old.items():
                    signal.signal(sig, handler)
                return False
        return _Handlers()

