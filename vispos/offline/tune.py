"""Filter tuning against ground truth with optuna (``vispos tune``).

Each trial replays the raw fixes log (vispos/offline/replay.py, the live filter code)
with candidate ``filter`` settings and scores the output with
vispos/offline/evaluation.py. The log is split in time: the first ``1 - holdout`` of
its frames are the *tuning* part, whose objective the search minimises; the
last ``holdout`` are *held back* and only reported, to show the tuned settings
are not fitted to the noise of the part they were tuned on. (The filter runs
over the whole log in every trial; each part is scored on its own outputs.)

Objective (metres, lower is better), on the outputs of one part::

    J = median horizontal error of the status-ok outputs
        + 0.05 m * |ln(mean horizontal NEES / 2)|     (covariance honesty: 2 = consistent)
        + 0.5 m  * (1 - availability)                  (ok outputs / frames)

or 10 m when the part has no ok output. Searched (``SEARCH_SPACE``): the
process noises ``accel_noise_mps2``, ``yaw_accel_noise_radps2``,
``heave_sigma_m``, ``tilt_sigma_rad``, the fix covariance scale
``fix_noise_scale`` and the gate, as ``gate_nines`` = -log10(1 -
``gate_probability``) (3 = 0.999).

Reproducible: the TPE sampler is seeded; with one worker and a private
(in-memory) study, the same ``--seed`` gives the same trials. Workers on one
machine (``--workers N``) share a journal file in the output directory; many
machines share a study through ``--storage`` (any SQLAlchemy RDB URL, e.g.
``postgresql://user@host/db``), each worker seeding its sampler with
``seed + 7919 * worker_index`` so they do not repeat each other's first trials.
Trial order then depends on timing, so results are not bit-reproducible.
"""

from __future__ import annotations

import math
import os
import socket
import time
from dataclasses import dataclass
from pathlib import Path

from vispos.config import Config, FilterConfig
from vispos.errors import VisposError
from vispos.files import write_atomic

SEARCH_SPACE: dict[str, tuple[float, float, bool]] = {
    # name: (low, high, log scale)
    "accel_noise_mps2": (0.02, 5.0, True),
    "yaw_accel_noise_radps2": (0.005, 1.0, True),
    "heave_sigma_m": (0.005, 0.3, True),
    "tilt_sigma_rad": (0.005, 0.2, True),
    "fix_noise_scale": (0.3, 5.0, True),
    "gate_nines": (0.7, 6.0, False),
}
NEES_WEIGHT_M = 0.05
AVAILABILITY_WEIGHT_M = 0.5
NO_OUTPUT_J = 10.0
SEED_STRIDE = 7919
DEFAULT_STUDY = "vispos-tune"
STORAGE_TRIES = 5


def objective_from_metrics(m: dict) -> float:
    """J (m) from a vispos.offline.evaluation.compute_metrics dict (see the module docstring)."""
    med = m["filtered_all"]["horizontal_m"]["median"]
    nees = m["nees_horizontal"]["mean"]
    avail = m["availability"]["fraction"]
    if med is None or nees is None or avail is None:
        return NO_OUTPUT_J
    nees_pen = abs(math.log(max(nees, 1e-9) / 2.0))
    return float(med + NEES_WEIGHT_M * nees_pen + AVAILABILITY_WEIGHT_M * (1.0 - avail))


def params_to_filter(params: dict) -> dict:
    """optuna params -> FilterConfig keys."""
    out = {k: float(v) for k, v in params.items() if k != "gate_nines"}
    if "gate_nines" in params:
        out["gate_probability"] = 1.0 - 10.0 ** (-float(params["gate_nines"]))
    return out


def filter_to_params(f: FilterConfig) -> dict:
    """FilterConfig -> optuna params, clipped into the search space (to enqueue the start)."""
    vals = {k: getattr(f, k) for k in SEARCH_SPACE if k != "gate_nines"}
    vals["gate_nines"] = -math.log10(1.0 - f.gate_probability)
    return {k: min(max(v, SEARCH_SPACE[k][0]), SEARCH_SPACE[k][1]) for k, v in vals.items()}


def with_filter(cfg: Config, updates: dict) -> Config:
    """A copy of ``cfg`` with ``filter`` keys replaced (validated: ConfigError on bad values)."""
    from vispos.config import config_from_dict

    data = cfg.model_dump(mode="json")
    data["filter"].update(updates)
    return config_from_dict(data, "tuned config")


def config_yaml(cfg: Config, header: str = "") -> str:
    import yaml

    return header + yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False)


@dataclass
class Problem:
    """Everything a trial needs: the config, the parsed logs and the time split."""

    cfg: Config
    fixes_path: str
    truth_path: str
    holdout: float
    skip_bad: bool = False

    def __post_init__(self):
        from vispos.geometry import Rig
        from vispos.offline.evaluation import read_truth_track
        from vispos.offline.replay import read_fix_log

        if not 0.0 < self.holdout < 1.0:
            raise VisposError(f"--holdout must be between 0 and 1, got {self.holdout}")
        self.log = read_fix_log(self.fixes_path, skip_bad=self.skip_bad)
        self.truth = read_truth_track(self.truth_path, self.cfg.datum, skip_bad=self.skip_bad)
        self.rig = Rig.from_config(self.cfg)
        self.markers = {i: m.center_ned_m for i, m in self.rig.markers.items()}
        self.frame_times = sorted(f.t_s for f in self.log.frames)
        if len(self.frame_times) < 10:
            raise VisposError(f"{self.fixes_path}: {len(self.frame_times)} frame lines; tuning "
                              "needs at least 10 frames (and a log from vispos run / process)")
        k = min(max(int(round(len(self.frame_times) * (1.0 - self.holdout))), 1),
                len(self.frame_times) - 1)
        self.split_t_s = self.frame_times[k]

    def evaluate(self, filter_updates: dict) -> dict:
        """Replay with these filter settings; J and the key numbers on both parts."""
        from vispos.offline.evaluation import compute_metrics
        from vispos.offline.replay import replay

        cfg = with_filter(self.cfg, filter_updates)
        res = replay(cfg, self.log, self.markers)
        out = {}
        for part, lo, hi in (("tune", -math.inf, self.split_t_s),
                             ("holdout", self.split_t_s, math.inf)):
            m = compute_metrics(self.rig, self.truth, res.estimates, res.gates,
                                frame_times_s=self.frame_times, t_from_s=lo, t_to_s=hi)
            out[part] = {"J": objective_from_metrics(m),
                         "median_h_m": m["filtered_all"]["horizontal_m"]["median"],
                         "mean_nees": m["nees_horizontal"]["mean"],
                         "availability": m["availability"]["fraction"]}
        return out


def make_storage(spec: str | None):
    """``spec``: None (in memory), ``journal:PATH`` or an RDB URL."""
    import optuna

    if spec is None:
        return None
    if spec.startswith("journal:"):
        from optuna.storages.journal import JournalFileBackend, JournalStorage

        return JournalStorage(JournalFileBackend(spec.removeprefix("journal:")))
    # Workers starting together on a fresh database race to create optuna's tables (the loser
    # gets an IntegrityError), and a server may still be starting: retry a few times.
    for attempt in range(STORAGE_TRIES):
        try:
            return optuna.storages.RDBStorage(spec)
        except ImportError as exc:
            raise VisposError(f"--storage {spec}: {exc} (PostgreSQL needs the psycopg package: "
                              "pip install 'psycopg[binary]')") from None
        except Exception as exc:  # SQLAlchemy/driver errors: a URL or server problem
            if attempt == STORAGE_TRIES - 1:
                raise VisposError(f"--storage {spec}: {type(exc).__name__}: "
                                  f"{str(exc).splitlines()[0]} (tried {STORAGE_TRIES} times)") \
                    from None
            time.sleep(0.5 * (attempt + 1))
    raise AssertionError("unreachable")


def open_study(storage, study_name: str, seed: int):
    import optuna

    sampler = optuna.samplers.TPESampler(seed=seed, n_startup_trials=5)
    return optuna.create_study(storage=storage, study_name=study_name, direction="minimize",
                               sampler=sampler, load_if_exists=True)


def optimise(problem: Problem, study, n_trials: int, worker: str, on_trial=None) -> None:
    """Run ``n_trials`` trials of ``problem`` in ``study`` (this process)."""
    def objective(trial):
        params = {k: trial.suggest_float(k, lo, hi, log=log)
                  for k, (lo, hi, log) in SEARCH_SPACE.items()}
        r = problem.evaluate(params_to_filter(params))
        trial.set_user_attr("worker", worker)
        for part in ("tune", "holdout"):
            for k, v in r[part].items():
                trial.set_user_attr(f"{part}_{k}", v)
        return r["tune"]["J"]

    callbacks = [lambda study, trial: on_trial()] if on_trial is not None else []
    study.optimize(objective, n_trials=n_trials, callbacks=callbacks, catch=(VisposError,))


def _local_worker(args) -> int:
    """One of --workers N processes on this machine (spawned)."""
    import optuna

    (cfg_json, fixes, truth, holdout, skip_bad, storage_spec, study_name, seed, n_trials,
     index) = args
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    from vispos.config import config_from_dict

    problem = Problem(config_from_dict(cfg_json), fixes, truth, holdout, skip_bad)
    study = open_study(make_storage(storage_spec), study_name, seed + SEED_STRIDE * index)
    optimise(problem, study, n_trials, f"{socket.gethostname()}:{os.getpid()}")
    return n_trials


@dataclass
class TuneResult:
    start: dict
    best: dict
    best_params: dict
    best_number: int
    n_trials: int
    workers: list[str]
    best_config: Config
    split_t_s: float


def tune(problem: Problem, n_trials: int, workers: int = 1, storage: str | None = None,
         study_name: str = DEFAULT_STUDY, seed: int = 0, worker_index: int = 0,
         out_dir: Path | None = None, quiet: bool = False) -> tuple[TuneResult, object]:
    """Search, then read the study's best trial. Returns (TuneResult, study)."""
    import optuna

    from vispos.progress import Progress

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    if n_trials < 0 or workers < 1:
        raise VisposError("--trials must be >= 0 and --workers >= 1")
    spec = storage
    if spec is None and workers > 1:
        if out_dir is None:
            raise VisposError("--workers > 1 needs an output directory or --storage")
        out_dir.mkdir(parents=True, exist_ok=True)
        journal = out_dir / "study.journal"
        if journal.exists():
            journal.unlink()
        spec = f"journal:{journal}"
    store = make_storage(spec)
    study = open_study(store, study_name, seed + SEED_STRIDE * worker_index)
    if n_trials == 0 and not study.trials:
        raise VisposError(f"study {study_name!r} has no trials: nothing to collect (--trials 0)")
    start = problem.evaluate({})  # the starting config as given (the enqueued trial is clipped)
    if n_trials and not study.trials:
        study.enqueue_trial(filter_to_params(problem.cfg.filter),
                            user_attrs={"start_config": True})
    with Progress(f"vispos tune {study_name}", n_trials, quiet) as prog:
        if workers == 1 and n_trials:
            optimise(problem, study, n_trials, f"{socket.gethostname()}:{os.getpid()}",
                     on_trial=prog.advance)
        elif n_trials:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            shares = [n_trials // workers + (1 if k < n_trials % workers else 0)
                      for k in range(workers)]
            base = len(study.trials)
            ctx = mp.get_context("spawn")
            with ProcessPoolExecutor(workers, mp_context=ctx) as pool:
                futs = [pool.submit(_local_worker, (
                    problem.cfg.model_dump(mode="json"), problem.fixes_path, problem.truth_path,
                    problem.holdout, problem.skip_bad, spec, study_name, seed,
                    shares[k], worker_index * workers + k)) for k in range(workers) if shares[k]]
                done_seen = 0
                while not all(f.done() for f in futs):
                    time.sleep(0.3)
                    n = len(study.get_trials(deepcopy=False, states=_finished())) - base
                    if n > done_seen:
                        prog.advance(n - done_seen)
                        done_seen = n
                for f in futs:
                    f.result()
                n = len(study.get_trials(deepcopy=False, states=_finished())) - base
                prog.advance(max(n - done_seen, 0))
    complete = study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
    if not complete:
        raise VisposError(f"study {study_name!r}: no trial completed")
    bt = study.best_trial
    best_cfg = with_filter(problem.cfg, params_to_filter(bt.params))
    best = {part: {k.removeprefix(part + "_"): v for k, v in bt.user_attrs.items()
                   if k.startswith(part + "_")} for part in ("tune", "holdout")}
    return TuneResult(start, best, dict(bt.params), bt.number, len(complete),
                      sorted({t.user_attrs.get("worker", "?") for t in complete}), best_cfg,
                      problem.split_t_s), study


def _finished():
    import optuna

    return (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.FAIL,
            optuna.trial.TrialState.PRUNED)


def _fmt(v, scale=1.0, nd=2):
    return "-" if v is None else f"{v * scale:.{nd}f}"


def format_result(r: TuneResult) -> str:
    """What `vispos tune` prints: start vs best on the tuning and held-back parts."""
    head = f"{'':22}{'J (m)':>8}{'median cm':>11}{'NEES':>7}{'avail %':>9}"
    lines = [f"objective J = median horizontal error + {NEES_WEIGHT_M} m * |ln(NEES/2)| + "
             f"{AVAILABILITY_WEIGHT_M} m * (1 - availability); split at t = {r.split_t_s:.3f} s",
             head, "-" * len(head)]
    for name, d in (("start, tuning part", r.start["tune"]),
                    ("start, held back", r.start["holdout"]),
                    (f"best #{r.best_number}, tuning part", r.best["tune"]),
                    (f"best #{r.best_number}, held back", r.best["holdout"])):
        lines.append(f"{name:22}{_fmt(d.get('J'), 1, 4):>8}{_fmt(d.get('median_h_m'), 100, 1):>11}"
                     f"{_fmt(d.get('mean_nees')):>7}{_fmt(d.get('availability'), 100, 1):>9}")
    s, b = r.start["holdout"]["J"], r.best["holdout"]["J"]
    if s > 0:
        lines.append(f"held-back objective {s:.4f} -> {b:.4f} m ({100 * (b - s) / s:+.1f} %)")
    if b > s:
        lines.append("warning: the best trial is worse than the starting config on the held-back "
                     "part: it is fitted to the tuning part (too short or unlike the rest); keep "
                     "the starting config or tune on a longer log")
    lines.append(f"{r.n_trials} trials complete in the study, from {len(r.workers)} worker(s)")
    lines.append("best filter settings: " + ", ".join(
        f"{k} {v:.6g}" for k, v in params_to_filter(r.best_params).items()))
    return "\n".join(lines)


def write_outputs(r: TuneResult, study, out_dir: Path, source: str) -> tuple[Path, Path]:
    """best.yaml, tune_report.md and trials.csv, each via a temporary name and a rename."""
    import optuna

    out_dir.mkdir(parents=True, exist_ok=True)

    def put(name: str, text: str) -> Path:
        return write_atomic(out_dir / name, text)

    header = (f"# vispos tune: best of {r.n_trials} trials (trial #{r.best_number}) of study "
              f"{study.study_name!r}, from {source}\n"
              f"# tuning-part J {r.best['tune'].get('J', float('nan')):.4f} m, held-back J "
              f"{r.best['holdout'].get('J', float('nan')):.4f} m (see tune_report.md)\n")
    best = put("best.yaml", config_yaml(r.best_config, header))
    trials = sorted(study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,)),
                    key=lambda t: t.value)
    keys = list(SEARCH_SPACE)
    csv_lines = [",".join(["number", "value", "holdout_J", "worker", *keys])]
    for t in sorted(trials, key=lambda t: t.number):
        csv_lines.append(",".join([str(t.number), repr(t.value),
                                   repr(t.user_attrs.get("holdout_J")),
                                   str(t.user_attrs.get("worker", "")),
                                   *(repr(t.params[k]) for k in keys)]))
    put("trials.csv", "\n".join(csv_lines) + "\n")
    md = [f"# vispos tune: study `{study.study_name}`", "", f"Source: {source}", "",
          "```", format_result(r), "```", "", "## Best 10 trials (tuning-part objective)", "",
          "| trial | J tune (m) | J held back (m) | worker | "
          + " | ".join(keys) + " |", "|" + "---|" * (4 + len(keys))]
    for t in trials[:10]:
        md.append(f"| {t.number} | {t.value:.4f} | {_fmt(t.user_attrs.get('holdout_J'), 1, 4)} | "
                  f"{t.user_attrs.get('worker', '')} | "
                  + " | ".join(f"{t.params[k]:.4g}" for k in keys) + " |")
    report = put("tune_report.md", "\n".join(md) + "\n")
    return best, report
