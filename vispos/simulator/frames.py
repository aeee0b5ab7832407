"""Frame pairs of a scenario, rendered in this process or in a process pool, in order.

Every image depends only on (scenario, frame index, camera index), so the pool
gives bit-identical frames to a single process. Workers are forked where the
platform can (no re-import of the caller's ``__main__``, so scripts without a
``__main__`` guard work), else spawned; each builds its own renderer once and
limits OpenCV to one thread.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vispos.simulator.render import SceneRenderer
from vispos.simulator.scenario import Scenario
from vispos.simulator.timing import FrameSpec, frame_schedule
from vispos.simulator.trajectory import Trajectory

PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1]


@dataclass(frozen=True)
class RenderedPair:
    index: int
    t_left_s: float
    left: np.ndarray
    t_right_s: float | None
    right: np.ndarray | None


class FrameMaker:
    """Renderer + trajectory of one scenario: ``pair(i)`` renders frame i,
    ``render_spec(schedule[k])`` the k-th delivered frame (:mod:`vispos.simulator.timing`)."""

    def __init__(self, scenario: Scenario):
        self.scenario = scenario
        self.renderer = SceneRenderer(scenario)
        self.trajectory = Trajectory(scenario)
        self.stereo = len(self.renderer.cameras) > 1
        self.schedule = frame_schedule(scenario, self.stereo)
        self._by_index = {s.index: s for s in self.schedule}

    def spec(self, index: int) -> FrameSpec:
        """The delivered frame with this index (a dropped one: as it would have been)."""
        s = self._by_index.get(index)
        if s is not None:
            return s
        t_l = self.scenario.frame_time_s(index)
        t_r = t_l + self.scenario.stereo.right_time_offset_s if self.stereo else None
        return FrameSpec(index, t_l, t_r, t_l, t_r)

    def times(self, index: int) -> tuple[float, float | None]:
        s = self.spec(index)
        return s.t_left_s, s.t_right_s

    def _image(self, camera_index: int, t_true_s: float, index: int) -> np.ndarray:
        ph = self.scenario.photometric
        p, R = self.trajectory.pose(t_true_s)
        poses = None
        if ph.exposure_s > 0:
            ts = t_true_s + ph.exposure_s * (np.linspace(0.0, 1.0, ph.exposure_samples) - 0.5)
            poses = [(*self.trajectory.pose(float(t)), float(t)) for t in ts]
        return self.renderer.render(camera_index, p, R, t_true_s, index, exposure_poses=poses)

    def render_spec(self, spec: FrameSpec) -> RenderedPair:
        left = self._image(0, spec.t_left_true_s, spec.index)
        right = None
        if spec.t_right_true_s is not None:
            right = self._image(1, spec.t_right_true_s, spec.index)
        return RenderedPair(spec.index, spec.t_left_s, left, spec.t_right_s, right)

    def pair(self, index: int) -> RenderedPair:
        return self.render_spec(self.spec(index))

    def delivered(self, k: int) -> RenderedPair:
        """The k-th delivered frame."""
        return self.render_spec(self.schedule[k])


def frame_names(index: int) -> tuple[str, str]:
    return f"left/{index:06d}.png", f"right/{index:06d}.png"


def write_pair(pair: RenderedPair, out_dir: Path) -> None:
    ln, rn = frame_names(pair.index)
    if not cv2.imwrite(str(out_dir / ln), pair.left, PNG_PARAMS):
        raise OSError(f"cannot write {out_dir / ln}")
    if pair.right is not None and not cv2.imwrite(str(out_dir / rn), pair.right, PNG_PARAMS):
        raise OSError(f"cannot write {out_dir / rn}")


# ------------------------------------------------------------------ the pool
_MAKER: FrameMaker | None = None
_INIT_ERROR: BaseException | None = None


def _init_worker(scenario: Scenario, forked: bool) -> None:
    global _MAKER
    if not forked:
        cv2.setNumThreads(1)  # (a forked child already has 1: calling it there can deadlock)
    try:
        _MAKER = FrameMaker(scenario)
    except Exception as exc:  # noqa: BLE001 - re-raised by every task (a raising initializer
        global _INIT_ERROR    # makes multiprocessing restart workers forever)
        _INIT_ERROR = exc


def _maker() -> FrameMaker:
    if _MAKER is None:
        raise RuntimeError(f"simulator worker set-up failed: {_INIT_ERROR!r}")
    return _MAKER


def _render_task(k: int) -> RenderedPair:
    """The k-th delivered frame."""
    return _maker().delivered(k)


def _write_task(args: tuple[int, str]) -> int:
    index, out_dir = args
    write_pair(_maker().pair(index), Path(out_dir))
    return index


def default_workers(workers: int | None) -> int:
    return max(1, os.cpu_count() or 1) if workers is None else max(1, int(workers))


def ordered_map(scenario: Scenario, task: Callable, items: list, workers: int | None,
                lookahead: int | None = None, local: Callable | None = None) -> Iterator:
    """Results of ``task(item)`` in order; ``workers`` processes (1 = this process, through
    ``local(maker, item)``); at most ``lookahead`` tasks in flight (memory bound)."""
    n_workers = default_workers(workers)
    if n_workers <= 1 or len(items) <= 1:
        maker = FrameMaker(scenario)
        for it in items:
            yield local(maker, it)
        return
    ahead = lookahead or 2 * n_workers
    cfg = scenario.load_rig_config()  # fail here, in the caller, on a bad config
    forked = "fork" in mp.get_all_start_methods()
    if forked:  # the ray grids, computed once here, are inherited by every worker
        from vispos.geometry import Rig
        from vispos.simulator.render import undistorted_grid

        for g in Rig.from_config(cfg).cameras:
            undistorted_grid(g.K, g.D, g.size_px)
    ctx = mp.get_context("fork" if forked else "spawn")
    # OpenCV's thread pool does not survive fork(): a child that touches it deadlocks.
    # Shrink it to one thread (threads joined) while forking, then restore it here.
    prev_threads = cv2.getNumThreads()
    if forked:
        cv2.setNumThreads(1)
    try:
        pool = ctx.Pool(n_workers, initializer=_init_worker, initargs=(scenario, forked))
    finally:
        if forked:
            cv2.setNumThreads(prev_threads)
    with pool:
        pending: deque = deque()
        it = iter(items)
        for item in it:
            pending.append(pool.apply_async(task, (item,)))
            if len(pending) >= ahead:
                break
        while pending:
            res = pending.popleft().get()
            nxt = next(it, None)
            if nxt is not None:
                pending.append(pool.apply_async(task, (nxt,)))
            yield res
