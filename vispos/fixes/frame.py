"""The frame logic of the fixes: duplicate ids (phantoms, decoys) and the consistency
checks across one frame's fixes (marker sizes, reprojection, epipolar, agreement between
a marker's fixes, the map's marker-to-marker distances, an unsynchronised pair).

Who may touch this: vispos.fixes.maker.FixMaker (a mixin of it, as
vispos/fixes/learning.py is: it reads ``self.rig``, ``self.checks``, ``self.stats`` and
makes mono fixes with ``self.mono_fixes``, vispos/fixes/mono.py); the single checks are in
vispos/fixes/checks.py.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import numpy as np

from vispos.fixes.checks import (
    check_agreement,
    check_epipolar,
    check_map,
    check_reproj,
    check_size,
)
from vispos.geometry import CameraGeometry
from vispos.records import Fix, MarkerObservation
from vispos.validity import check_finite

MAX_DUPLICATE_CHOICES = 256  # joint choices of duplicated ids' copies tried per image


def flagged(f: Fix, **flags) -> Fix:
    """A copy of ``f`` with ``flags`` added to (or replaced in) its ``extra``: a Fix is
    never changed once made (the filter, the logs and the ROI tracker may hold it)."""
    return replace(f, extra={**f.extra, **flags})


def _key(f: Fix) -> tuple:
    """A frame's per-marker fix as the mono and stereo fixes key their poses by it."""
    return (f.method, f.marker_id, f.t_s)



class FrameChecks:
    """Duplicate resolution and the frame's consistency checks of a FixMaker."""

    # -- duplicate ids: phantoms and decoys -------------------------------------------
    def _resolve_duplicates(self, cam: CameraGeometry, obs: list[MarkerObservation],
                            frame_index: int | None, dropped: list[Fix]
                            ) -> list[MarkerObservation]:
        """Of several copies of one id in an image keep the one whose position fits the map
        with the other markers in view (the ``map`` check); keep none when no copy or more
        than one fits, or when no other marker is in view to tell them apart. The mono fix
        of every copy not kept goes to ``dropped`` with ``check_failed = "duplicate: ..."``
        (logged, never fused).

        Several ids duplicated at once are resolved together: every choice of one copy (or
        none) per duplicated id is checked against the map with the markers seen once, and
        of the choices that fit with the most ids, a copy is kept where they all agree on it;
        an id they leave open is then tried alone, as before. One id at a time, the copies
        of the others were no reference: a phantom copy as far from the one marker seen once
        as the real one cannot be told from it by distance (held-out rehearsal: a phantom 4
        and a wrong-size 3 beside the sample's 3, 4, 5). At most ``MAX_DUPLICATE_CHOICES``
        choices are tried; beyond that, one id at a time."""
        dup = [o for o in obs if o.duplicate]
        if not dup:
            return obs
        keep = [o for o in obs if not o.duplicate]
        ref = {}
        for o, f in zip(keep, self.mono_fixes(cam, keep, None), strict=True):
            if f is not None and f.reproj_px <= self.checks.max_reproj_px:
                ref[o.marker_id] = (f.p_marker_body_m, f.cov_body_m2)
        centres = {i: m.center_ned_m for i, m in self.rig.markers.items()}
        ids = sorted({o.marker_id for o in dup})
        copies = {mid: [o for o in dup if o.marker_id == mid] for mid in ids}
        fixes = {mid: self.mono_fixes(cam, copies[mid], frame_index) for mid in ids}
        usable = {mid: [k for k, f in enumerate(fixes[mid])
                        if f is not None and f.reproj_px <= self.checks.max_reproj_px] for mid in ids}

        def fits(choice: dict[int, int]) -> bool:
            pos = {**ref, **{mid: (fixes[mid][k].p_marker_body_m, fixes[mid][k].cov_body_m2)
                             for mid, k in choice.items()}}
            if len(pos) < 2:
                return False
            failed, conflict = check_map(pos, centres, self.checks)
            return not failed and not conflict

        n_choices = math.prod(len(usable[mid]) + 1 for mid in ids)
        kept_k: dict[int, int | None] = {}
        if n_choices <= MAX_DUPLICATE_CHOICES:
            best: list[dict[int, int]] = []
            for combo in itertools.product(*[[None] + usable[mid] for mid in ids]):
                choice = {mid: k for mid, k in zip(ids, combo, strict=True) if k is not None}
                if not choice or (best and len(choice) < len(best[0])) or not fits(choice):
                    continue
                if best and len(choice) > len(best[0]):
                    best = []
                best.append(choice)
            for mid in ids:
                picks = {c.get(mid) for c in best}
                kept_k[mid] = picks.pop() if len(picks) == 1 else None
        for mid in ids:
            if kept_k.get(mid) is None:  # one id at a time against the markers seen once
                ok = [k for k in usable[mid] if ref and fits({mid: k})]
                kept_k[mid] = ok[0] if len(ok) == 1 else None
        for mid in ids:
            k_kept = kept_k[mid]
            if k_kept is not None:
                # the real copy now: its edge noise is smoothed on its track like any marker's
                # (unsmoothed, a kept copy's fixes were overconfident: rehearsal NEES 6.4 aided)
                keep += self.smooth_edge_noise([replace(copies[mid][k_kept], duplicate=False)])
                self.stats.duplicates_resolved += 1
            alone = not ref and len(ids) == 1
            why = (f"duplicate: id {mid} seen {len(copies[mid])} times in the {cam.name} image; "
                   + ("this copy does not fit the map with the other markers" if k_kept is not None
                      else "no other marker in view tells the copies apart" if alone
                      else "not exactly one copy fits the map"))
            for k, f in enumerate(fixes[mid]):
                if k == k_kept:
                    continue
                self.stats.duplicates_dropped += 1
                if f is not None:
                    dropped.append(flagged(f, check_failed=why))
        return keep

    # -- consistency checks ---------------------------------------------------------
    def _check_per_marker(self, fixes: list[Fix]) -> dict[int, str]:
        c = self.checks
        failed: dict[int, str] = {}
        for i, f in enumerate(fixes):
            why = check_finite(f)
            if why is not None:
                failed[i] = why
        # size first: a stereo square of the wrong size fails every fix of its marker and
        # time (the mono fixes assume the mapped size, so they fit their corners and are wrong)
        for i, f in enumerate(fixes):
            if f.method != "stereo" or i in failed:
                continue
            why = check_size(f.extra["side_m"], f.extra["side_sigma_m"],
                             self.rig.markers[f.marker_id].size_m, c)
            if why is not None:
                for j, g in enumerate(fixes):
                    if g.marker_id == f.marker_id and abs(g.t_s - f.t_s) < 1e-9:
                        failed.setdefault(j, why)
        for i, f in enumerate(fixes):
            if i not in failed:
                why = check_reproj(f, c.max_reproj_px) or check_epipolar(f, c)
                if why is not None:
                    failed[i] = why
        # agreement of the fixes of one marker at one capture time
        by_key: dict[tuple[float, int], list[int]] = {}
        for i, f in enumerate(fixes):
            if i not in failed:
                by_key.setdefault((f.t_s, f.marker_id), []).append(i)
        split: list[list[int]] = []
        for idx in by_key.values():
            if len(idx) >= 2:
                out = check_agreement(fixes, idx, c)
                for i, why in out.items():
                    failed.setdefault(i, why)
                if len(idx) == 2 and set(out) == set(idx) and all(fixes[i].method.startswith("mono") for i in idx):
                    split.append(idx)
        for idx in split:
            self._settle_split_monos(fixes, idx, failed)
        return failed

    def _unsynchronised(self, fixes: list[Fix], failed: dict[int, str]) -> str | None:
        """The reason a stereo pair's images are not of one instant, or None: at least two
        markers triangulated, and every one of them failed ``size``, ``agree`` or
        ``epipolar`` (the two cameras' views of it disagree). A right image from another instant stamped as the
        left's (a driver that stamps the pair once, a dropped trigger) shifts every marker
        in it; a phantom or decoy upsets one marker, not all. Such a pair's stereo fixes
        fail with this reason; its mono fixes (and each camera's multi) go on flagged
        ``unsynchronised``, and the filter takes at most one camera's."""
        stereo_ids = {f.marker_id for f in fixes if f.method == "stereo"}
        if len(stereo_ids) < 2:
            return None
        upset = {fixes[i].marker_id for i, why in failed.items()
                 if fixes[i].marker_id in stereo_ids and why.startswith(("size", "agree", "epipolar"))}
        if upset != stereo_ids:
            return None
        return (f"pair: the cameras disagree on all {len(stereo_ids)} markers seen by both "
                "(an unsynchronised pair, whatever its stamps say)")

    def _settle_split_monos(self, fixes: list[Fix], idx: list[int], failed: dict[int, str]) -> None:
        """Two mono fixes of one marker (one per camera) that disagree fail each other's
        agreement check, though often one camera saw the marker and the other a phantom copy
        of its id. Each is held against the other markers' fixes of the same time that
        passed their checks (marker-to-marker distance against the map,
        :func:`check_map`): when exactly one fits, it is kept, and the other fails the map
        check. Phantom scene: 13 good mono fixes had been kept out this way."""
        t = fixes[idx[0]].t_s
        mid = fixes[idx[0]].marker_id
        others: dict[int, Fix] = {}
        for j, g in enumerate(fixes):
            if j in failed or g.marker_id == mid or abs(g.t_s - t) > 1e-9 or g.p_marker_body_m is None:
                continue
            cur = others.get(g.marker_id)
            if cur is None or np.trace(g.cov_body_m2) < np.trace(cur.cov_body_m2):
                others[g.marker_id] = g
        if not others:
            return
        centres = {i: m.center_ned_m for i, m in self.rig.markers.items()}
        fits = {}
        for i in idx:
            pos = {k: (g.p_marker_body_m, g.cov_body_m2) for k, g in others.items()}
            pos[mid] = (fixes[i].p_marker_body_m, fixes[i].cov_body_m2)
            bad, conflict = check_map(pos, centres, self.checks)
            fits[i] = (mid not in bad and mid not in conflict, bad.get(mid))
        good = [i for i in idx if fits[i][0]]
        if len(good) == 1:
            keep = good[0]
            drop = next(i for i in idx if i != keep)
            del failed[keep]
            why = fits[drop][1] or (f"map: {fixes[drop].method} of marker {mid} does not fit the "
                                    f"other markers (its other camera's fix does)")
            failed[drop] = why

    def _check_map(self, fixes: list[Fix], failed: dict[int, str]) -> set[tuple[float, int]]:
        """Marker-to-marker distances against the map, per capture time; marks failures in
        ``failed`` and returns the (t_s, id) in conflict."""
        conflict: set[tuple[float, int]] = set()
        by_t: dict[tuple[float, str], dict[int, Fix]] = {}
        for i, f in enumerate(fixes):
            if i in failed:
                continue
            # an unsynchronised pair's cameras are checked each on its own
            key = (f.t_s, f.method if f.extra.get("unsynchronised") else "")
            cur = by_t.setdefault(key, {}).get(f.marker_id)
            # the best fix of the marker represents it: stereo, else the tighter mono
            if cur is None or np.trace(f.cov_body_m2) < np.trace(cur.cov_body_m2):
                by_t[key][f.marker_id] = f
        centres = {i: m.center_ned_m for i, m in self.rig.markers.items()}
        for (t, cam), reps in by_t.items():
            bad, conf = check_map({i: (f.p_marker_body_m, f.cov_body_m2) for i, f in reps.items()},
                                  centres, self.checks)
            conflict |= {(t, i) for i in conf}
            for j, g in enumerate(fixes):
                if (abs(g.t_s - t) < 1e-9 and g.marker_id in bad
                        and (not cam or g.method == cam)):
                    failed.setdefault(j, bad[g.marker_id])
        return conflict
