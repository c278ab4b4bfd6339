"""Experiment presets: complete configurations of a run (sizes, VAE, training, acquisition, rounds, evaluation)."""
from __future__ import annotations

import dataclasses

from . import acquisition as acq
from . import active, train, vae
from .checks import MAX_POINTS, is_int


@dataclasses.dataclass(frozen=True)
class Preset:
    """A complete experiment configuration.

    n_initial: |D_0| (random paper-range pressures); initial_epochs: training of model 0;
    max_rounds / adopt_total: stop after this many rounds or once this many points were adopted.
    """

    name: str
    n_initial: int
    initial_epochs: int
    max_rounds: int
    adopt_total: int
    vae: vae.VAEConfig
    train: train.TrainConfig
    acq: acq.AcqConfig
    al: active.ALConfig
    chunk: int = 64  # points per robot call while collecting D_0
    # evaluation (tensegrax reproduce)
    ref_random: int = 2000  # random samples in the reference reachable set
    ref_azimuths: int = 32  # coordinated bends: azimuths x amplitudes x 2 sharpnesses
    ref_amplitudes: int = 8
    ik_samples: int = 100  # z* samples per IK target (paper: 100)
    ik_projection: int = 5  # steps of each decoded posture onto the learned forward model (vae.project; 0: none)
    interference_samples: int = 512  # training rows re-settled per model for the strut-clearance row
    rings: int = 6  # IK error by distance from the axis: rings from the axis to the reference set's rim
    ring_targets: int = 8  # reference tips per ring

    # the integer fields and their least values: |D_0| >= 2 (y's statistics need two rows), no rounds or
    # no adoption allowed (a run of model 0 alone)
    _LEAST = {"n_initial": 2, "initial_epochs": 1, "max_rounds": 0, "adopt_total": 0, "chunk": 1, "ref_random": 1,
              "ref_azimuths": 1, "ref_amplitudes": 1, "ik_samples": 1, "ik_projection": 0, "interference_samples": 1,
              "rings": 1, "ring_targets": 1}

    def __post_init__(self):
        bad = [f"{k}={getattr(self, k)!r} (needs an integer >= {lo})" for k, lo in self._LEAST.items()
               if not is_int(getattr(self, k), lo)]
        if not bad and self.n_initial > MAX_POINTS:
            bad.append(f"n_initial={self.n_initial} is above {MAX_POINTS:,} (D_0 is held in memory)")
        S = self.al.new_per_round
        if not bad and self.max_rounds > 0 and self.n_initial < S:  # a round replaces S of the |D_0| online points
            bad.append(f"n_initial={self.n_initial} is below the {S} points a round adds (new_per_round): the online "
                       f"training set holds |D_0| points and a round replaces S of them")
        if bad:  # before any measurement: a bad override is refused here, not rounds later
            raise ValueError(f"preset {self.name!r}: " + ", ".join(bad))

    #: fields only ``tensegrax reproduce``'s evaluation reads: not part of an active-learning run's identity
    EVALUATION_FIELDS = ("ref_random", "ref_azimuths", "ref_amplitudes", "ik_samples", "ik_projection",
                         "interference_samples", "rings", "ring_targets")

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    def run_config(self) -> dict:
        """What an active-learning run depends on (``run.json``'s preset): everything but the evaluation's."""
        return {k: v for k, v in self.to_json().items() if k not in self.EVALUATION_FIELDS}


PRESETS = {
    # Minutes on a 2-core CPU with the C MuJoCo robot: the README's main job.
    "small": Preset(
        name="small", n_initial=600, initial_epochs=100, max_rounds=6, adopt_total=10 ** 9,
        vae=vae.VAEConfig(hidden=(256, 128, 64)),
        train=train.TrainConfig(epochs=100, batch_size=100),
        # Raw sigmas (relative=False) here: at this size they reach the outer shell and relative
        # weights do not (300 points, 3 rounds, CPU, seed 0: active shell coverage 0.014 raw vs 0.0
        # relative; random D0 0.0); at the paper's size it is the other way round (acquisition.py).
        acq=acq.AcqConfig(populations=16, samples=64, elites=8, iterations=6, a=0.5, relative=False),
        al=active.ALConfig(new_per_round=48, cem_budget=3, candidates=64, epochs_per_round=10),
        ref_random=400, ref_azimuths=16, ref_amplitudes=4, ik_samples=16, interference_samples=128),
    # The paper (section IV): 40,000 initial points, 500 epochs at batch 100, ~170 new points a round
    # until 30,000 were adopted (~176 rounds). Training per round is a short warm-started fine-tune
    # (the paper trained for the ~5 min the robot needed for 170 points).
    "paper": Preset(
        name="paper", n_initial=40000, initial_epochs=500, max_rounds=400, adopt_total=30000,
        vae=vae.VAEConfig(),
        train=train.TrainConfig(epochs=500, batch_size=100),
        acq=acq.AcqConfig(populations=64, samples=256, elites=16, iterations=10, a=0.5),
        al=active.ALConfig(new_per_round=176, cem_budget=8, candidates=512, epochs_per_round=5),
        chunk=8192, ref_random=20000, ref_azimuths=64, ref_amplitudes=16, ik_samples=100),
}


def get_preset(name: str, **overrides) -> Preset:
    """A preset by name, with top-level fields replaced (e.g. ``max_rounds=3``)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return dataclasses.replace(PRESETS[name], **overrides)
