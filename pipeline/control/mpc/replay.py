"""Record the inputs a fleet backend receives in a run, and replay them through another backend.

Used by the backend equivalence test and benchmark: a SUMO run drives one backend through
``RecordingFleet``; ``replay`` then feeds the identical sequence of start / stop / step calls to
fresh backends, whose outputs must agree (open loop: every backend sees the same inputs).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

_IN = ("slot", "position_m", "speed_mps", "accel_mps2", "leader_rear_m", "leader_speed_mps",
       "leader_accel_mps2", "leader_slot", "desired_speed_mps", "arrived")
_OUT = ("accel_mps2", "status", "mode", "iterations", "slack_active")


@dataclass
class Recording:
    """Calls in order: ("start", slot, vehicle_id), ("stop", slot), ("step", time_s, inputs,
    outputs); inputs hold ``leader_key`` too when the loop passed it."""

    events: list = field(default_factory=list)

    @property
    def n_vehicle_steps(self) -> int:
        return sum(len(e[2]["slot"]) for e in self.events if e[0] == "step")


class RecordingFleet:
    """Wraps a fleet backend and records every call (inputs copied) and its outputs."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.backend = inner.backend
        self.recording = Recording()

    def start(self, slot: int, vehicle_id: str) -> None:
        self.recording.events.append(("start", int(slot), vehicle_id))
        self.inner.start(slot, vehicle_id)

    def stop(self, slot: int) -> None:
        self.recording.events.append(("stop", int(slot)))
        self.inner.stop(slot)

    def step(self, time_s, *arrays, leader_key=None):
        out = self.inner.step(time_s, *arrays, leader_key=leader_key)
        ins = {k: np.array(a, copy=True) for k, a in zip(_IN, arrays)}
        if leader_key is not None:  # the multi-lane loop names each PV (leader-change rules)
            ins["leader_key"] = np.array(leader_key, copy=True)
        outs = {k: np.array(getattr(out, k), copy=True) for k in _OUT}
        self.recording.events.append(("step", float(time_s), ins, outs))
        return out


def replay(fleet, recording: Recording) -> dict[str, np.ndarray]:
    """Feed ``recording`` to ``fleet``; the outputs of every step, concatenated."""
    chunks: dict[str, list] = {k: [] for k in _OUT}
    for ev in recording.events:
        if ev[0] == "start":
            fleet.start(ev[1], ev[2])
        elif ev[0] == "stop":
            fleet.stop(ev[1])
        else:
            out = fleet.step(ev[1], *[ev[2][k] for k in _IN], leader_key=ev[2].get("leader_key"))
            for k in _OUT:
                chunks[k].append(np.array(getattr(out, k), copy=True))
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in chunks.items()}


def replay_alternating(fleets: dict, recording: Recording) -> tuple[dict[str, float],
                                                                    dict[str, dict[str, np.ndarray]]]:
    """Feed ``recording`` to every fleet of ``fleets`` (name -> fresh backend), event by event
    in turn, so all see the same machine noise (benchmarks: A/B in one process). Returns each
    fleet's process time inside ``step`` (s) and its outputs, concatenated."""
    cpu = dict.fromkeys(fleets, 0.0)
    outs: dict[str, dict[str, list]] = {k: {o: [] for o in _OUT} for k in fleets}
    for ev in recording.events:
        for name, fleet in fleets.items():
            if ev[0] == "start":
                fleet.start(ev[1], ev[2])
            elif ev[0] == "stop":
                fleet.stop(ev[1])
            else:
                args = [ev[2][k] for k in _IN]
                c0 = time.process_time()
                out = fleet.step(ev[1], *args, leader_key=ev[2].get("leader_key"))
                cpu[name] += time.process_time() - c0
                for o in _OUT:
                    outs[name][o].append(np.array(getattr(out, o), copy=True))
    return cpu, {k: {o: np.concatenate(v) for o, v in d.items()} for k, d in outs.items()}


def recorded_outputs(recording: Recording) -> dict[str, np.ndarray]:
    """The outputs the recorded backend gave in the run itself."""
    steps = [e for e in recording.events if e[0] == "step"]
    return {k: np.concatenate([e[3][k] for e in steps]) if steps else np.zeros(0) for k in _OUT}
