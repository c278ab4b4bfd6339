"""The evaluation's models trained from scratch (``tensegrax reproduce``'s stage between active learning and the
evaluation): the random, active and all-measured models, each read back from ``eval/`` under its digest or trained,
in one vmapped run on an accelerator (:func:`train.fit_sets`) or one run a set on a CPU (:func:`train.fit_seeds`).
The random model's seed 0 is active learning's model 0 where that was trained alike. :class:`TrainingsAhead`
compiles the one run beside the rounds, at a capacity known before they end."""
from __future__ import annotations

import jax

from . import train
from .background import Background
from .pipeline import MODEL0
from .presets import Preset
from .store import load_model, model_key, save_model

#: models whose tips are normalised by another set's tips than their own: the all-measured model's by D_0's
#: (the random data), which keeps the resolution near the axis where D_0 is dense (docs/learning.md, "The final model")
Y_NORM = {"all": "random"}


def one_run() -> bool:
    """Whether every missing model trains in one vmapped run (on an accelerator) rather than one run a set."""
    return jax.default_backend() != "cpu"


def trainings_capacity(preset: Preset) -> int:
    """The most rows the all-measured set of a run of ``preset`` can hold: D_0 and every point the rounds adopt
    (they stop at ``adopt_total``, so the last round ends below ``adopt_total + new_per_round``, or at
    ``max_rounds``)."""
    S = preset.al.new_per_round
    return preset.n_initial + min(preset.adopt_total + S - 1, preset.max_rounds * S)


class TrainingsAhead(Background):
    """The one vmapped training of a reproduction's missing models (random seeds 1.., the active and all-measured
    models' seeds 0..; seed 0 of the random model is model 0), compiled in a thread (:func:`train.precompile_sets`,
    started by :meth:`start`) at :func:`trainings_capacity`'s rows, before the sets exist."""

    def __init__(self, preset: Preset, model_seeds: int):
        self.capacity, self.models = trainings_capacity(preset), 3 * int(model_seeds) - 1
        super().__init__("precompile-train", train.precompile_sets, preset.vae, preset.train, self.models,
                         self.capacity, preset.initial_epochs, start=False)

    def capacity_for(self, n_models: int, rows: int) -> int | None:
        """The capacity the one training of ``n_models`` sets of at most ``rows`` rows pads to: the compiled one
        where it fits and pads at most 1 % (an epoch's extra steps), else None (the largest set's, compiled
        then). Waits for that compile first, so one program is never compiled twice."""
        if n_models != self.models or not self.capacity - self.capacity // 100 <= rows <= self.capacity:
            return None
        self.join()
        return self.capacity


def models(ev, sets: dict, n: int) -> dict:
    """{name: the models of training seeds 0..n-1} for every set (``ev``: the reproduction's stage state,
    ``reproduction._Eval``), each read back from eval/ or trained from
    scratch, y normalised as :data:`Y_NORM` says. The missing ones train in vmapped runs: on an accelerator all
    of them in one (:func:`train.fit_sets`; K models there cost little more than one), on a CPU one a set
    (:func:`train.fit_seeds`). A model is the same either way, up to float rounding. The random model's seed 0 is
    active learning's model 0 where that was trained alike (its key is the one asked for): it is read, not trained."""
    cfg, tc = ev.preset.vae, ev.preset.train
    tag = lambda name, k: name if k == 0 else f"{name}_seed{k}"  # seed 0 keeps the key and folder it always had
    got, todo = {}, []
    for name, (u, y) in sets.items():
        norm = {"y_norm": Y_NORM[name]} if name in Y_NORM else {}
        keys = [model_key(cfg, tc, ev.bounds, u, y, ev.preset.initial_epochs, ev.seed, k, **norm) for k in range(n)]
        got[name] = [load_model(ev.out / "eval" / f"{tag(name, k)}_model", key, cfg) for k, key in enumerate(keys)]
        for k, hit in enumerate(got[name]):
            ev.cached[tag(name, k)] = hit is not None
        if any(hit is not None for hit in got[name]):
            ev.say(f"the {name} model, training seeds {[k for k in range(n) if got[name][k] is not None]}: read back "
                   "from eval/ (same data, configuration and seed)")
        if name == "random" and got[name][0] is None:  # active learning's model 0, where it was trained alike
            got[name][0] = load_model(ev.out / "active" / MODEL0, keys[0], cfg)
            if got[name][0] is not None:
                ev.say("the random model: active learning's model 0 (the same data, configuration and key)")
                save_model(ev.out / "eval" / "random_model", keys[0], *got[name][0])
        todo += [(name, k, keys[k]) for k in range(n) if got[name][k] is None]
    groups = [todo] if one_run() else [[t for t in todo if t[0] == s] for s in sets]
    for group in filter(None, groups):
        for (name, k, key), hit in zip(group, _train_group(ev, sets, group)):
            save_model(ev.out / "eval" / f"{tag(name, k)}_model", key, *hit)
            got[name][k] = hit
    return got


def _train_group(ev, sets: dict, group: list) -> list:
    """The models of ``group`` [(set name, training seed, digest)] trained from scratch in one vmapped run."""
    from tqdm import tqdm

    names = list(dict.fromkeys(t[0] for t in group))
    seeds = sorted({t[1] for t in group})
    ev.say(f"training the {', '.join(names)} model{'s' if len(names) > 1 else ''} from scratch on "
           f"{' / '.join(str(len(sets[s][0])) for s in names)} points, training seeds {seeds}")
    keys = [train.scratch_key(ev.seed, k) for _, k, _ in group]
    with tqdm(total=ev.preset.initial_epochs, unit="epoch", desc=f"train the {', '.join(names)} model",
              disable=not ev.progress) as bar:
        def tick(done, m):
            bar.update(done - bar.n)
            bar.set_postfix(loss=f"{float(m['loss'][:, -1].mean()):.3f}")

        cfg, tc, E = ev.preset.vae, ev.preset.train, ev.preset.initial_epochs
        if len(names) == 1:
            u, y = sets[names[0]]
            other = Y_NORM.get(names[0])
            return train.fit_seeds(cfg, tc, ev.bounds, u, y, keys, E, on_chunk=tick,
                                   y_norm=None if other is None else sets[other][1])
        data = [(*sets[name], sets[Y_NORM[name]][1] if name in Y_NORM else None) for name, _, _ in group]
        cap = None if ev.trainings is None else ev.trainings.capacity_for(len(data), max(len(d[0]) for d in data))
        return train.fit_sets(cfg, tc, ev.bounds, data, keys, E, on_chunk=tick, capacity=cap)
