"""The place search against a visual map: windows, priors, sequences, margins.

Pure numpy. The descriptors it compares come from ``core.place_descriptors`` (patchnorm) or
``models.descriptors`` (CNN), indexed by ``core.descriptor_index``.

The search follows the paper's protocol (candidates: about 100 keyframes around the query's
place) and SeqSLAM (optional sequence matching at constant velocity). Where the window sits is the
prior's choice (:class:`Prior`): the query's known place, the peak of a route filter driven by
odometry (``core.route_filter``), or nowhere (global). Every result states the window it searched,
so an evaluation or a user can tell a windowed hit from a global one.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from enum import StrEnum
from typing import ClassVar

import numpy as np

from dmc_mapping.core.descriptor_index import DescriptorIndex
from dmc_mapping.core.parameters import Rule, coerce_choices, param, validate_fields
from dmc_mapping.core.route_filter import HELD_TRACK_SHARPENING, FilterParams, RouteFilter

#: Keyframe rows inside +-this many rows of the best match are "the same place" when the margin
#: (distance to the runner-up) is measured.
DEFAULT_EXCLUSION = 2


class WindowUnit(StrEnum):
    KEYFRAMES = "keyframes"
    METRES = "metres"


def contrast_enhance(values: np.ndarray, radius: int) -> np.ndarray:
    """SeqSLAM's local contrast enhancement along the map: each distance as a z-score against the
    rows within +-radius of it. Without it, a sequence sum is dominated by frames that are far
    from everything (night, tunnels) and sequence matching does worse than single frames."""
    values = np.asarray(values, dtype=np.float64)
    count = values.shape[0]
    if count == 0:
        return values
    padded = np.concatenate([[0.0], np.cumsum(values)])
    padded_sq = np.concatenate([[0.0], np.cumsum(values * values)])
    positions = np.arange(count)
    lo = np.maximum(positions - radius, 0)
    hi = np.minimum(positions + radius + 1, count)
    n = hi - lo
    mean = (padded[hi] - padded[lo]) / n
    variance = np.maximum((padded_sq[hi] - padded_sq[lo]) / n - mean * mean, 0.0)
    std = np.sqrt(variance)
    return np.where(std > 1e-12, (values - mean) / np.where(std > 1e-12, std, 1.0), 0.0)


class Prior(StrEnum):
    """Where the search window comes from."""

    KNOWN = "known"  # centred on the query's true place (the paper's protocol; evaluations only)
    TRACKING = "tracking"  # centred on the route filter's estimate (a robot without a prior)
    NONE = "none"  # always global


#: tracking is "confident" when this share of the belief lies within the exclusion zone of its peak
#: (0.5 let a track lost at the end of a growing map stay confident 90 m behind the robot; measured
#: through the node with ``evaluate live-localization``, 0.6 left no such pose)
CONFIDENT_BELIEF = 0.6
#: a confident track's peak follows the odometry over this many queries, within this many grid
#: cells or this share of the distance driven, whichever is larger
MOTION_CHECK_QUERIES = 10
MOTION_CHECK_CELLS = 2.0
MOTION_CHECK_SHARE = 0.2
#: a map must hold this many exclusion zones (2 x exclusion + 1 keyframes each) before any match on
#: it is confident: on a smaller one a zone is most of the map, and being "in it" says nothing
MIN_MAP_ZONES = 2


def min_confident_keyframes(exclusion: int) -> int:
    """The smallest map on which a match can be confident (:data:`MIN_MAP_ZONES`)."""
    return MIN_MAP_ZONES * (2 * exclusion + 1)


#: while the map grows, a tracked match whose peak lies farther behind the newest keyframe than this
#: many (spread + keyframe spacing) is not confident: measured through the node, every confident pose
#: from a place not yet mapped was a track lost at the frontier and followed 90-100 m behind it
FRONTIER_SPREADS = 3.0


def frontier_refusal(result: MatchResult, frontier_m: float) -> str | None:
    """Why a tracked match on a growing map is not confident, ``frontier_m`` metres of path behind
    its newest keyframe (a robot mapping as it drives is at that frontier), or None."""
    if frontier_m <= FRONTIER_SPREADS * (result.spread_m + result.keyframe_spacing_m):
        return None
    return f"the map grows {frontier_m:.1f} m ahead of the belief's peak: a robot mapping as it drives is at its frontier"


@dataclass(frozen=True)
class SearchParams:
    """Where and how a query is searched for, each field declared once (``core.parameters``): the
    localizer node's parameters and the evaluations' validation come from these fields."""

    prior: Prior = param(
        Prior.TRACKING, "tracking: a route filter driven by odometry centres the window and its spread enters the "
        "pose covariance; none: always global; known: the query's true place (evaluations only).")
    window: float = param(100.0, "Candidates around the prior's place, total width (0 = always global).",
                          min=0.0, max=1.0e9)
    window_unit: WindowUnit = param(WindowUnit.KEYFRAMES, "Unit of window.")
    sequence_length: int = param(1, "Query frames matched as a sequence (1 = single frame).", min=1, max=200)
    velocity_min: float = param(0.8, "Sequence: slowest map advance per query advance (path ratio with odometry, "
                                "rows per frame without).", min=0.0, max=100.0, min_exclusive=True)
    velocity_max: float = param(1.25, "Sequence: fastest map advance per query advance.", min=0.0, max=100.0,
                                min_exclusive=True)
    velocity_steps: int = param(5, "Sequence: velocities tried between velocity_min and velocity_max.", min=1, max=100)
    min_margin: float = param(0.5, "A match is confident when its margin (runner-up gap in score standard "
                              "deviations) reaches this.", min=0.0, max=100.0)
    exclusion: int = param(DEFAULT_EXCLUSION, "Keyframes either side of a match ignored for its margin.",
                           min=0, max=1000)
    faiss_candidates: int = param(64, "Top-k taken from faiss (single-frame global search) for the margin.",
                                  min=2, max=100000)
    contrast_radius: int = param(5, "Sequence: keyframes either side for SeqSLAM contrast enhancement (0 = off).",
                                 min=0, max=1000)
    route_filter: FilterParams = field(default_factory=FilterParams)  # tracking: motion and measurement model

    def __post_init__(self) -> None:
        coerce_choices(self)  # "none", "metres" (ROS parameters, command lines) become the enums

    RULES: ClassVar[tuple[Rule, ...]] = (
        Rule("velocity_min <= velocity_max", ("velocity_min", "velocity_max"), lambda low, high: low <= high),
    )

    def validate(self) -> None:
        validate_fields(self)
        self.route_filter.validate()

    def replace(self, **changes) -> SearchParams:
        params = replace(self, **changes)
        params.validate()
        return params


@dataclass(frozen=True)
class MatchResult:
    keyframe_id: int
    row: int
    distance: float  # descriptor distance from the query to the matched keyframe
    score: float  # what was minimised: the distance, or the sequence's mean enhanced distance
    margin: float  # (runner-up outside the exclusion zone - best) / std of the candidates' scores; nan = no runner-up
    confident: bool
    global_search: bool
    window_start_id: int  # first and last keyframe id of the candidates searched
    window_end_id: int
    n_candidates: int
    velocity: float  # sequence velocity of the best alignment (1.0 for single-frame matching)
    scene_class: str
    position: tuple[float, float, float]
    spread_m: float = math.nan  # tracking: the belief's spread around its peak (metres of path); nan otherwise
    reason: str = ""  # why the match is, or is not, confident (localizer/match's ``reason``)
    off_map_m: float = 0.0  # tracking: how far past the map's end (or before its start) the belief's peak lies
    #: tracking: the map's route at the belief's peak, between the keyframes around it (the peak is
    #: finer than the keyframe spacing), clamped to the map's ends; None for other priors
    route_position: tuple[float, float, float] | None = None
    keyframe_spacing_m: float = 0.0  # mean path gap between the matched keyframe and its neighbours
    peak_path: float = math.nan  # tracking: the belief's peak (metres along the map's path); nan otherwise

    @property
    def window_label(self) -> str:
        return "global" if self.global_search else f"{self.window_start_id}..{self.window_end_id}"


@dataclass
class _PastQuery:
    descriptor: np.ndarray
    path_position: float | None
    cache: np.ndarray = field(default_factory=lambda: np.zeros(0))  # row -> distance (nan = not yet computed)


class Localizer:
    """Per-query place search with the state of one query stream.

    The window of candidates is centred by the prior: ``known`` on the query's true place (given
    to :meth:`localize` as ``known_path``), ``tracking`` on the peak of a :class:`RouteFilter`
    driven by the query's odometry (``path_position``: metres along its own path, None when
    unknown), ``none`` nowhere (global). Tracking measures globally while the belief inside the
    window is below ``min_window_mass`` (start-up, lost, kidnapped) and reports the belief's peak,
    not the best-scoring candidate."""

    def __init__(self, index: DescriptorIndex, params: SearchParams = SearchParams()) -> None:
        params.validate()
        self.index = index
        self._params = params
        self._history: deque[_PastQuery] = deque(maxlen=params.sequence_length)
        self._filter: RouteFilter | None = None
        self._last_path: float | None = None  # the previous query's odometry path position
        self._queries = 0
        self._track: deque[tuple[float, float]] = deque(maxlen=MOTION_CHECK_QUERIES)  # (odometry path, peak path)

    @property
    def params(self) -> SearchParams:
        return self._params

    @params.setter
    def params(self, params: SearchParams) -> None:
        params.validate()
        if params != self._params:  # cached sequence scores depend on the parameters
            self._history = deque(maxlen=params.sequence_length)
        if params.route_filter != self._params.route_filter:
            self._filter = None
        self._params = params

    @property
    def tracking(self) -> bool:
        """Whether the route filter holds a confident estimate (always False for other priors)."""
        return self._filter is not None and len(self._filter) == len(self.index) and self._belief_confident()

    def reset(self) -> None:
        """Forget the stream's state (map replaced, or a new traversal)."""
        self._history.clear()
        self._filter = None
        self._last_path = None
        self._queries = 0
        self._track.clear()

    def narrow(self, position: Sequence[float], stddev_m: float) -> None:
        """A pose prior (``initialpose``, GPS) in the map frame: the route filter's belief is
        multiplied by a Gaussian around the keyframe nearest ``position``."""
        if len(self.index) == 0:
            return
        row = int(np.argmin(np.linalg.norm(self.index.positions - np.asarray(position, dtype=np.float64), axis=1)))
        self._route_filter().narrow(float(self.index.path_positions[row]), stddev_m)

    def window_rows(self, centre_path: float) -> np.ndarray | None:
        """Rows of the window centred on a map path position; None = global (window 0, a window as
        large as the map, or a window in metres that holds no keyframe)."""
        params = self._params
        if params.window <= 0:
            return None
        size = len(self.index)
        if params.window_unit is WindowUnit.KEYFRAMES:
            width = max(round(params.window), 1)
            if width >= size:
                return None
            centre = self.index.nearest_row_by_path(centre_path)
            start = min(max(centre - width // 2, 0), size - width)
            return np.arange(start, start + width)
        rows = np.flatnonzero(np.abs(self.index.path_positions - centre_path) <= params.window / 2.0)
        return None if rows.size == 0 or rows.size >= size else rows

    def localize(
        self, descriptor: np.ndarray, path_position: float | None = None, known_path: float | None = None
    ) -> MatchResult | None:
        """Best keyframe for this query (None on an empty map). ``known_path``: the map path
        position of the query's true place, required by ``prior: known``."""
        index = self.index
        if len(index) == 0:
            return None
        query = index.prepare(np.asarray(descriptor, dtype=np.float32).reshape(1, -1))[0]
        if query.shape[0] != index.dim:
            raise ValueError(f"query descriptor has {query.shape[0]} values, the map's have {index.dim}")
        if not np.all(np.isfinite(query)):
            raise ValueError("query descriptor contains non-finite values")
        if path_position is not None and not math.isfinite(path_position):
            path_position = None
        params = self._params
        if params.prior is Prior.KNOWN and (known_path is None or not math.isfinite(known_path)):
            raise ValueError("prior 'known' needs the query's true place (known_path)")
        self._history.appendleft(_PastQuery(query, path_position))
        self._queries += 1

        route = self._route_filter() if params.prior is Prior.TRACKING else None
        if route is not None:
            self._predict(route, path_position)
            candidates = self._tracking_window(route)
        elif params.prior is Prior.KNOWN:
            candidates = self.window_rows(float(known_path))  # type: ignore[arg-type]
        else:
            candidates = None
        global_search = candidates is None
        if params.sequence_length == 1 and global_search and index.uses_faiss():
            rows, raw = index.faiss_search(query, max(params.faiss_candidates, 2 * params.exclusion + 2))
            scores, velocities = raw.astype(np.float64), np.ones(len(rows))
        else:
            rows = np.arange(len(index)) if global_search else candidates
            if params.sequence_length == 1:
                raw = index.distances(query, None if global_search else rows)
                scores, velocities = raw.astype(np.float64), np.ones(len(rows))
            else:
                scores, velocities = self._sequence_scores(rows)
                raw = None
        if route is None:
            return self._pick(rows, scores, velocities, raw, global_search, int(np.argmin(scores)))
        route.update(None if global_search and rows.size == len(index) else rows, scores, 1.0 / params.sequence_length)
        peak_row, peak_path, _ = route.estimate()
        hits = np.flatnonzero(rows == peak_row)
        chosen = int(hits[0]) if hits.size else None
        result = self._pick(rows, scores, velocities, raw, global_search, chosen, peak_row)
        path = index.path_positions
        off_map = max(float(path.min()) - peak_path, peak_path - float(path.max()), 0.0)
        confident, reason = self._belief_verdict(route, peak_row, off_map)
        if path_position is not None:
            self._track.append((path_position, peak_path))
        if confident and (lag := self._motion_disagreement(route.resolution)) is not None:
            confident, reason = False, lag
        spread = route.peak_rms(HELD_TRACK_SHARPENING if confident else 1.0)  # an unconfident belief: all of it counts
        return replace(result, confident=confident, reason=reason, spread_m=spread, off_map_m=off_map,
                       route_position=self._route_position(peak_path), peak_path=peak_path)  # fmt: skip

    def _route_filter(self) -> RouteFilter:
        """The filter over the current map, rebuilt (belief carried over) when the map has grown."""
        if self._filter is None:
            self._filter = RouteFilter(self.index.path_positions, self._params.route_filter)
        elif len(self._filter) != len(self.index):
            self._filter.resize(self.index.path_positions, keep_belief=True)
        return self._filter

    def _predict(self, route: RouteFilter, path_position: float | None) -> None:
        """Motion update by the odometry distance since the previous query (none without odometry)."""
        if path_position is not None and self._last_path is not None:
            route.predict(path_position - self._last_path)
        if path_position is not None:
            self._last_path = path_position

    def _tracking_window(self, route: RouteFilter) -> np.ndarray | None:
        """The window around the belief's peak, or None (global): every ``global_interval`` queries,
        while the belief in the window is too low, and while the filter suspects it is lost."""
        filter_params = self._params.route_filter
        due = filter_params.global_interval > 0 and self._queries % filter_params.global_interval == 0
        _, peak_path, _ = route.estimate()
        rows = self.window_rows(peak_path)
        if rows is None or due or route.lost_share > 0.0 or (
            route.mass_of_rows(rows, with_ends=True) < filter_params.min_window_mass
        ):
            return None
        return rows

    def _belief_confident(self) -> bool:
        assert self._filter is not None
        peak_row, peak_path, _ = self._filter.estimate()
        path = self.index.path_positions
        return self._belief_verdict(self._filter, peak_row, max(path[0] - peak_path, peak_path - path[-1], 0.0))[0]

    def _belief_verdict(self, route: RouteFilter, peak_row: int, off_map_m: float) -> tuple[bool, str]:
        """(confident, why) of the route filter's belief: enough of it near its peak, on a map
        large enough to tell places apart, and not past the map's ends."""
        exclusion = self._params.exclusion
        if (refusal := self._map_size_refusal()) is not None:
            return False, refusal
        off = route.off_map_share
        if off >= CONFIDENT_BELIEF:
            return False, f"beyond the map: {100 * off:.0f} % of the belief lies past its ends ({off_map_m:.1f} m)"
        zone = np.arange(max(peak_row - exclusion, 0), min(peak_row + exclusion, len(route) - 1) + 1)
        held = route.mass_of_rows(zone)
        verdict = held >= CONFIDENT_BELIEF
        comparison = ">=" if verdict else "<"
        return verdict, (f"belief {100 * held:.0f} % within {exclusion} keyframes of its peak "
                         f"({comparison} {100 * CONFIDENT_BELIEF:.0f} %)")  # fmt: skip

    def _motion_disagreement(self, resolution: float) -> str | None:
        """Why the belief's peak does not follow the odometry over the last queries, or None: a
        track moves with the robot, while a peak held at a hub, at the end of a map the robot has
        driven past, or on a wrong stretch moving at another speed does not (measured through the
        node on a growing map: every confident pose from a place not yet mapped was one)."""
        if len(self._track) < MOTION_CHECK_QUERIES:
            return None
        (odometry_then, peak_then), (odometry_now, peak_now) = self._track[0], self._track[-1]
        driven, moved = odometry_now - odometry_then, peak_now - peak_then
        allowed = max(MOTION_CHECK_CELLS * resolution, MOTION_CHECK_SHARE * abs(driven))
        if abs(moved - driven) <= allowed:
            return None
        return (f"the belief's peak moved {moved:.1f} m over the last {len(self._track)} frames, the odometry "
                f"{driven:.1f} m")  # fmt: skip

    def _map_size_refusal(self) -> str | None:
        needed = min_confident_keyframes(self._params.exclusion)
        size = len(self.index)
        return None if size >= needed else f"map too small for a confident match: {size} keyframes, {needed} needed"

    def _route_position(self, peak_path: float) -> tuple[float, float, float]:
        """The map's route at a path position: interpolated between the keyframes around it on a map
        in path order (the nearest keyframe otherwise), held at the map's ends."""
        index = self.index
        path, positions = index.path_positions, index.positions
        if not index.monotonic or len(index) < 2:
            return tuple(float(v) for v in positions[index.nearest_row_by_path(peak_path)])  # type: ignore[return-value]
        return tuple(float(np.interp(peak_path, path, positions[:, axis])) for axis in range(3))  # type: ignore[return-value]

    def _sequence_scores(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """SeqSLAM: each candidate row scored by the mean (contrast-enhanced) distance along the
        best straight alignment of the last N queries, at constant velocity within the range.

        With odometry on every query, alignment is in path positions (a query that moved 12 m
        back is compared with the keyframe ~12 m back), which holds on maps with uneven keyframe
        spacing; without, it is in rows per query frame, as in SeqSLAM."""
        params = self._params
        history = list(self._history)
        velocities = np.linspace(params.velocity_min, params.velocity_max, params.velocity_steps)
        index = self.index
        now = history[0].path_position
        use_path = index.monotonic and now is not None and all(h.path_position is not None for h in history)
        size = len(index)
        total = np.tile(self._query_scores(history[0], rows), (len(velocities), 1))  # [V, C]
        counts = np.ones_like(total)
        for lag, past in enumerate(history[1:], start=1):
            if use_path:
                back = now - past.path_position  # metres the query moved since that frame
                targets = index.path_positions[rows][None, :] - velocities[:, None] * back
                aligned = index.rows_for_paths(targets.reshape(-1)).reshape(targets.shape)
                valid = targets >= index.path_positions[0] - 1e-9
            else:
                aligned = np.rint(rows[None, :] - velocities[:, None] * lag).astype(np.int64)
                valid = (aligned >= 0) & (aligned < size)
                aligned = np.clip(aligned, 0, size - 1)
            total += np.where(valid, self._query_scores(past, aligned), 0.0)
            counts += valid
        mean = total / counts
        best_v = np.argmin(mean, axis=0)
        return mean[best_v, np.arange(len(rows))], velocities[best_v]

    def _query_scores(self, past: _PastQuery, rows: np.ndarray) -> np.ndarray:
        """One query's (contrast-enhanced) distances to the given rows, computed once per row and
        kept while the query is in the sequence."""
        size = len(self.index)
        if past.cache.shape[0] < size:  # new query, or the live map grew since
            past.cache = np.concatenate([past.cache, np.full(size - past.cache.shape[0], np.nan)])
        flat = rows.reshape(-1)
        missing = flat[np.isnan(past.cache[flat])]
        if missing.size:
            first, last = int(missing.min()), int(missing.max())
            radius = self._params.contrast_radius
            lo, hi = max(first - radius, 0), min(last + radius, size - 1)
            raw = self.index.distances(past.descriptor, slice(lo, hi + 1)).astype(np.float64)
            enhanced = contrast_enhance(raw, radius) if radius > 0 else raw
            past.cache[first : last + 1] = enhanced[first - lo : last - lo + 1]
        return past.cache[flat].reshape(rows.shape)

    def _pick(
        self,
        rows: np.ndarray,
        scores: np.ndarray,
        velocities: np.ndarray,
        raw: np.ndarray | None,
        global_search: bool,
        chosen: int | None,
        chosen_row: int | None = None,
    ) -> MatchResult:
        """The result for candidate ``chosen`` (its position in ``rows``), or for ``chosen_row``
        when the route filter's peak is not among the candidates (a faiss global search)."""
        params = self._params
        best_row = int(rows[chosen]) if chosen is not None else int(chosen_row)  # type: ignore[arg-type]
        outside = np.abs(rows - best_row) > params.exclusion
        spread = float(np.std(scores))
        if chosen is not None and np.any(outside) and spread > 0:
            margin = (float(np.min(scores[outside])) - float(scores[chosen])) / spread
        else:
            margin = float("nan")
        confident = math.isfinite(margin) and margin >= params.min_margin
        if not math.isfinite(margin):
            reason = f"no runner-up more than {params.exclusion} keyframes away to measure a margin against"
        else:
            reason = f"margin {margin:.2f} {'>=' if confident else '<'} min_margin {params.min_margin:g}"
        if confident and (refusal := self._map_size_refusal()) is not None:
            confident, reason = False, refusal
        if raw is None or chosen is None:
            distance = float(self.index.distances(self._history[0].descriptor, slice(best_row, best_row + 1))[0])
        else:
            distance = float(raw[chosen])
        ids = self.index.ids
        window_rows = (0, len(self.index) - 1) if global_search else (int(rows.min()), int(rows.max()))
        return MatchResult(
            keyframe_id=int(ids[best_row]),
            row=best_row,
            distance=distance,
            score=float(scores[chosen]) if chosen is not None else math.nan,
            margin=margin,
            confident=confident,
            global_search=global_search,
            window_start_id=int(ids[window_rows[0]]),
            window_end_id=int(ids[window_rows[1]]),
            n_candidates=len(rows),
            velocity=float(velocities[chosen]) if chosen is not None else 1.0,
            scene_class=self.index.scene_classes[best_row],
            position=tuple(float(v) for v in self.index.positions[best_row]),
            reason=reason,
            keyframe_spacing_m=self.spacing_at(best_row),
        )

    def spacing_at(self, row: int) -> float:
        """Mean path gap from a keyframe to its neighbours (0 on a one-keyframe map)."""
        path = self.index.path_positions
        if len(path) < 2:
            return 0.0
        low, high = max(row - 1, 0), min(row + 1, len(path) - 1)
        return abs(float(path[high] - path[low])) / (high - low)
