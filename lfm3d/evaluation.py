"""The evaluation pipeline: pairs -> features -> matches -> relative pose -> per-pair records
(`lfm3d.statistics` turns records into table rows, `lfm3d.report` writes them).

A method is an extractor plus a matcher. Matchers by name: "mnn", "ratio", "lightglue",
"sparse_pnp" (keypoints <-> NOCS), "dense_pnp" (mask pixels <-> NOCS); or any callable
`match(pair, feats0, feats1) -> (matches0 (N0,), matching_scores0 (N0,))`, which is how a
trained matcher plugs in. `nocs_filter=d` filters a method's matches by NOCS distance
(appendix Table 2). NOCS comes from `nocs_maps(pair, i) -> (H,W,3)`; by default the rendered
NOCS of the pair (an oracle, until a NOCS network is used).

Per-pair records: method, pair index, name, category, instance ("category/id" of a rendered
pair, "" for a real one), angle, rot_err, t_err (degrees, 180 for failures), n_matches, seconds
(matching + pose, not features), and where ground truth exists (rendered depth) the match
counts predicted / correct / gt with precision and recall (`metrics.precision_recall`: NaN
where undefined).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Iterable

import numpy as np

from . import baselines, features, geometry, groundtruth, metrics
from .signals import memoized_source

# features of one pair: (feats0, feats1, labels (gt0, gt1) or None); feats = {keypoints (N,2),
# scores (N,), descriptors (N,C)}
PairFeatures = tuple[dict, dict, "tuple[np.ndarray, np.ndarray] | None"]


@dataclass(frozen=True)
class Method:
    name: str
    extractor: str | None                 # None for dense PnP (no keypoints)
    matcher: str | Callable
    nocs_filter: float | None = None
    nocs_maps: Callable | None = None     # this method's NOCS source (None: the pipeline's default)


NOCS_METHODS = ("sparse_pnp", "dense_pnp")


def oracle_nocs(pair: dict, i: int) -> np.ndarray:
    return pair[f"nocs{i}"]


def source_nocs(source: Callable) -> Callable:
    """`nocs_maps` from a signal source of `lfm3d.signals` (view dict {rgb, mask} -> (map (H,W,3),
    valid (H,W))), e.g. `experiments.estimators.ensure_nocs_net(scale, "shoe")`: NaN where not
    valid. The maps of the current pair are memoized (`signals.memoized_source`: methods of one
    pair share them)."""
    cached = memoized_source(source)

    def nocs_maps(pair: dict, i: int) -> np.ndarray:
        values, valid = cached({"rgb": pair[f"rgb{i}"], "mask": pair.get(f"mask{i}")})
        return np.where(valid[..., None], values, np.nan).astype(np.float32)

    return nocs_maps


def nocs_methods(label: str, nocs_maps: Callable | None = None) -> tuple[Method, ...]:
    """Sparse and dense PnP rows for a NOCS source called `label` (e.g. "network"), with
    `nocs_maps` (e.g. `source_nocs(experiments.estimators.ensure_nocs_net(scale, "shoe"))`)."""
    return (Method(f"NOCS ({label}) + Sparse-PnP", "aliked", "sparse_pnp", nocs_maps=nocs_maps),
            Method(f"NOCS ({label}) + Dense-PnP", None, "dense_pnp", nocs_maps=nocs_maps))


def _image_size(pair: dict, i: int) -> tuple[int, int]:
    h, w = pair[f"rgb{i}"].shape[:2]
    return w, h


def _match(method: Method, pair: dict, f0: dict, f1: dict, labels=None) -> tuple[np.ndarray, np.ndarray]:
    if callable(method.matcher):
        return method.matcher(pair, f0, f1)
    if method.matcher == "ground_truth":
        return ground_truth_matches(labels)
    if method.matcher == "mnn":
        return baselines.mutual_nearest_neighbours(f0["descriptors"], f1["descriptors"])
    if method.matcher == "ratio":
        return baselines.ratio_test(f0["descriptors"], f1["descriptors"], 0.8)
    if method.matcher == "lightglue":
        if method.extractor != "aliked":
            raise ValueError(f"{method.name}: the pretrained LightGlue expects ALIKED features")
        return baselines.lightglue_match(f0, f1, _image_size(pair, 0), _image_size(pair, 1))
    raise ValueError(f"{method.name}: unknown matcher {method.matcher!r}")


def ground_truth_matches(labels) -> tuple[np.ndarray, np.ndarray]:
    """Matcher "ground_truth": every ground-truth match of the features (gt0 >= 0), score 1:
    (matches0 (N0,), scores0 (N0,)), the upper bound of any matcher on these keypoints."""
    if labels is None:
        raise ValueError("the ground-truth matcher needs the features' labels (a rendered pair)")
    gt0 = np.asarray(labels[0])
    matches0 = np.where(gt0 >= 0, gt0, -1)
    return matches0, (matches0 >= 0).astype(np.float32)


def _nocs_at(pair: dict, i: int, kp: np.ndarray, nocs_maps: Callable) -> np.ndarray:
    values, _ = features.sample_map(nocs_maps(pair, i), kp, pair.get(f"mask{i}"))
    return values


def evaluate_pair(pair: dict, method: Method, feats: tuple[dict, dict] | None, labels=None,
                  nocs_maps: Callable = oracle_nocs, pose_cfg: metrics.PoseConfig = metrics.PoseConfig(),
                  matches: tuple[np.ndarray, np.ndarray] | None = None, keep_matches: bool = False) -> dict:
    """One record (module docstring) of `method` on `pair`, given the features of both views
    and, when known, the ground-truth labels (gt0, gt1) of those features; `matches`
    (matches0, scores0) skips the matcher (shared by methods that only filter its output).
    keep_matches: also store matches0, scores0 and gt0 (for `statistics.pr_counts`)."""
    T_gt = geometry.relative_pose(pair["cam_from_world0"], pair["cam_from_world1"])
    rendered = "instance" in pair and "depth0" in pair
    rec = {"method": method.name, "name": str(pair.get("name", "")), "category": str(pair.get("category", "")),
           "instance": f"{pair['category']}/{int(pair['instance'])}" if rendered else "",
           "angle": float(pair.get("angle", geometry.optical_axis_angle(pair["cam_from_world0"],
                                                                        pair["cam_from_world1"]))),
           "n_matches": np.nan, "predicted": np.nan, "correct": np.nan, "gt": np.nan,
           "precision": np.nan, "recall": np.nan}
    start = time.perf_counter()
    nocs_maps = method.nocs_maps or nocs_maps
    R = t = None
    if method.matcher == "dense_pnp":
        T = baselines.dense_pnp_relative_pose(nocs_maps(pair, 0), pair["mask0"], nocs_maps(pair, 1), pair["mask1"],
                                              pair["K0"], pair["K1"])
        R, t = (T[:3, :3], T[:3, 3]) if T is not None else (None, None)
    elif method.matcher == "sparse_pnp":
        f0, f1 = feats
        T = baselines.sparse_pnp_relative_pose(f0["keypoints"], _nocs_at(pair, 0, f0["keypoints"], nocs_maps),
                                               f1["keypoints"], _nocs_at(pair, 1, f1["keypoints"], nocs_maps),
                                               pair["K0"], pair["K1"])
        R, t = (T[:3, :3], T[:3, 3]) if T is not None else (None, None)
    else:
        f0, f1 = feats
        matches0, scores0 = matches if matches is not None else _match(method, pair, f0, f1, labels)
        if method.nocs_filter is not None:
            matches0, scores0 = baselines.nocs_filter(
                matches0, scores0, _nocs_at(pair, 0, f0["keypoints"], nocs_maps),
                _nocs_at(pair, 1, f1["keypoints"], nocs_maps), method.nocs_filter)
        ok = matches0 >= 0
        rec["n_matches"] = int(ok.sum())
        est = metrics.estimate_relative_pose(f0["keypoints"][ok], f1["keypoints"][matches0[ok]],
                                             pair["K0"], pair["K1"], pose_cfg)
        if est is not None:
            R, t = est[0], est[1]
        if labels is not None:
            c = metrics.match_counts(matches0, labels[0])
            rec.update(c)
            rec["precision"], rec["recall"] = metrics.precision_recall(matches0, labels[0])
            if keep_matches:
                rec.update(matches0=matches0, scores0=scores0, gt0=labels[0])
    rec["rot_err"], rec["t_err"] = metrics.relative_pose_error(T_gt, R, t)
    rec["seconds"] = time.perf_counter() - start
    return rec


def extracting_features(max_keypoints: int) -> Callable[[int, dict, str], PairFeatures]:
    """The default feature provider of `evaluate_pairs`: `features.extract` inside each view's
    mask, memoized per view (views shared by pairs are keyed by `view0`/`view1`), with the
    ground-truth labels of `groundtruth.match_labels` where the pair has rendered depth."""
    memo: dict = {}

    def features_of(k: int, pair: dict, extractor: str) -> PairFeatures:
        shared = "view0" in pair
        if not shared:
            memo.clear()                                   # per-pair views: keep one pair
        feats = []
        for i in (0, 1):
            key = (pair[f"view{i}"] if shared else (k, i), extractor)
            if key not in memo:
                memo[key] = features.extract(pair[f"rgb{i}"], pair.get(f"mask{i}"), extractor, max_keypoints)
            feats.append(memo[key])
        labels = (groundtruth.match_labels(feats[0]["keypoints"], feats[1]["keypoints"], pair)
                  if "depth0" in pair else None)
        return feats[0], feats[1], labels

    return features_of


def evaluate_pairs(pairs: Iterable[dict], methods: Iterable[Method], max_keypoints: int,
                   nocs_maps: Callable = oracle_nocs, pose_cfg: metrics.PoseConfig = metrics.PoseConfig(),
                   progress: bool = False, keep_matches: bool = False,
                   features_of: Callable[[int, dict, str], PairFeatures] | None = None) -> list[dict]:
    """Records of every method on every pair (keep_matches: see `evaluate_pair`). Features come
    from `features_of(k, pair, extractor)` (default `extracting_features(max_keypoints)`; the
    experiments pass features stored on disk), once per pair and extractor; matches once per
    extractor and named matcher. Methods that need NOCS are skipped on pairs without it, and
    the "ground_truth" matcher on pairs without labels (real photographs)."""
    methods = list(methods)
    features_of = features_of or extracting_features(max_keypoints)
    records = []
    for k, pair in enumerate(pairs):
        feats, matched, match_seconds = {}, {}, {}
        for method in methods:
            has_nocs = "nocs0" in pair or (method.nocs_maps or nocs_maps) is not oracle_nocs
            if (method.matcher in NOCS_METHODS or method.nocs_filter is not None) and not has_nocs:
                continue
            f0 = f1 = labels = None
            if method.extractor is not None:
                if method.extractor not in feats:
                    feats[method.extractor] = features_of(k, pair, method.extractor)
                f0, f1, labels = feats[method.extractor]
            if method.matcher == "ground_truth" and labels is None:
                continue                                  # a real pair: no ground-truth matches
            key = (method.extractor, method.matcher)
            if method.matcher in ("mnn", "ratio", "lightglue") and key not in matched:
                start = time.perf_counter()
                matched[key] = _match(method, pair, f0, f1)
                match_seconds[key] = time.perf_counter() - start
            rec = evaluate_pair(pair, method, None if f0 is None else (f0, f1), labels, nocs_maps, pose_cfg,
                                matched.get(key), keep_matches)
            rec["seconds"] += match_seconds.get(key, 0.0)
            rec["pair"] = k
            records.append(rec)
        if progress:
            print(f"\r{k + 1} pairs", end="", flush=True)
    if progress:
        print()
    return records


def memoized_matcher(match: Callable) -> Callable:
    """`match` remembering its last result, keyed by the identity of the pair's images and of
    the features: methods that only filter one matcher's output (NOCS filtering) share it. The
    key objects are held, so their identities cannot be reused by later pairs."""
    last: dict = {"key": ()}

    def cached(pair: dict, feats0: dict, feats1: dict):
        key = (pair["rgb0"], pair["rgb1"], feats0, feats1)
        if len(last["key"]) != 4 or not all(a is b for a, b in zip(key, last["key"])):
            last["key"], last["value"] = key, match(pair, feats0, feats1)
        return last["value"]

    return cached
