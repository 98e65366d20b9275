"""Route tracking: a histogram Bayes filter over the position along the map's route.

A robot without a prior does not know where on the map's route it is. The filter keeps a belief
over path position (metres along the keyframes' path, on a regular grid), moves it with the
odometry distance travelled since the last query (the motion model, with noise growing with the
distance), and multiplies it by the likelihood that descriptor similarity gives each keyframe
(the measurement). A few ambiguous frames only flatten the belief instead of losing the track;
a uniform share mixed in at each step (``kidnap_probability``) lets a global measurement pull the
belief to a new place after a kidnapping. The spread of the belief around its peak is the
position uncertainty a pose reports.

Pure numpy; the cost per query is a few vector passes over the grid (``bench localizer``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: kernel half-width of the motion noise, in standard deviations
KERNEL_SIGMAS = 3.0
#: the fit averages of re-localization start once the belief's spread is at most this many cells
TRACK_SPREAD_CELLS = 5
#: rate of each row's running average score (hubs: keyframes that look like every query)
ROW_TYPICAL_RATE = 0.2
#: share of a Gaussian within one standard deviation of its mean: what the reported spread holds
ONE_SIGMA_MASS = 0.6827
#: prior weight of a cell past the map's ends against one on it, when the belief starts over
OFF_MAP_PRIOR = 0.1
#: past the map's ends a cell takes its end keyframe's likelihood to the power exp(-cells past / this):
#: appearance cannot tell the last keyframe's place from one a few metres on, so odometry decides there
OFF_MAP_LIKENESS_CELLS = 2.0
#: the grid never has more cells than this: a map whose extent would need more gets coarser cells
MAX_CELLS = 1_000_000
#: a held track's spread is the RMS about the peak of its belief raised to this power (:meth:`RouteFilter.peak_rms`).
#: Chosen through the node on traversal_0 -> traversal_1 (``evaluate live-localization``, confident poses),
#: confirmed on 0 -> 2, 1 -> 2, 2 -> 0: see docs/localization.md
HELD_TRACK_SHARPENING = 3.0


@dataclass(frozen=True)
class FilterParams:
    """Motion and measurement model of :class:`RouteFilter` (defaults chosen on Nordland frames)."""

    resolution_m: float = 0.0  # grid step along the route; 0 = the median keyframe spacing
    motion_noise: float = 0.1  # odometry error per metre travelled (fraction of the distance)
    motion_noise_min_m: float = 0.0  # odometry error floor per query (metres); 0 = half a grid step
    kidnap_probability: float = 1e-3  # share of belief spread uniformly each query (re-localization)
    measurement_gain: float = 0.2  # likelihood = exp(-gain * z), z = the candidate's score in std devs
    min_window_mass: float = 0.9  # below this belief inside the window the measurement is global
    global_interval: int = 20  # also measure globally every this many queries (0 = only when lost)
    recovery_fast: float = 0.5  # augmented MCL: short-term average rate of the global measurements' fit (0 = off)
    recovery_slow: float = 0.05  # long-term rate; the belief is reset in part when short falls below long
    off_map_cells: int = 10  # grid cells of route modelled past each end of the map (no keyframe there)

    def validate(self) -> None:
        for name in ("resolution_m", "motion_noise", "motion_noise_min_m", "measurement_gain"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite value >= 0, got {value}")
        if not 0.0 <= self.kidnap_probability < 1.0:
            raise ValueError(f"kidnap_probability must lie in [0, 1), got {self.kidnap_probability}")
        if not 0.0 <= self.min_window_mass <= 1.0:
            raise ValueError(f"min_window_mass must lie in [0, 1], got {self.min_window_mass}")
        if self.off_map_cells < 0:
            raise ValueError(f"off_map_cells must be >= 0, got {self.off_map_cells}")
        if self.global_interval < 0:
            raise ValueError(f"global_interval must be >= 0, got {self.global_interval}")
        if not (0.0 <= self.recovery_fast <= 1.0 and 0.0 <= self.recovery_slow <= max(self.recovery_fast, 0.0)) and (
            self.recovery_fast > 0.0 or self.recovery_slow < 0.0
        ):
            raise ValueError(f"recovery rates need 0 <= slow <= fast <= 1, got {self.recovery_slow}, {self.recovery_fast}")


def standardised(scores: np.ndarray) -> np.ndarray:
    """Scores as z-values against their own median and standard deviation (scale-free, so one
    gain works for patchnorm, cnn and sequence scores); all zeros when they do not vary."""
    scores = np.asarray(scores, dtype=np.float64)
    spread = float(np.std(scores)) if scores.size else 0.0
    if spread <= 1e-12:
        return np.zeros_like(scores)
    return (scores - float(np.median(scores))) / spread


class RouteFilter:
    """Belief over path position along a map whose keyframes lie at ``path_positions`` (metres).

    Rows are the map's keyframe rows; the grid maps each cell to its nearest keyframe row, so
    unevenly spaced keyframes (DMC maps) are handled. Call :meth:`resize` when the map grows.

    The grid goes ``off_map_cells`` past each end of the map: cells with no keyframe, whose
    likelihood fades from the end keyframe's to that of a typical candidate with the distance past
    it. A robot driving past the map's end (a live map that has not reached it yet) moves its belief
    there instead of piling it on the last keyframe, so it is reported as off the map
    (:attr:`off_map_share`), never as confidently at the end; the grid's own ends hold what moves
    past them."""

    def __init__(self, path_positions: np.ndarray, params: FilterParams = FilterParams()) -> None:
        params.validate()
        self.params = params
        self.resize(path_positions)

    def resize(self, path_positions: np.ndarray, keep_belief: bool = False) -> None:
        """(Re)build the grid for the map's current rows (a live map grows); the belief restarts
        uniform, or with ``keep_belief`` is carried over by path position (new route: the floor)."""
        previous = (self.centres, self._belief) if keep_belief and hasattr(self, "_belief") else None
        learned = self._learned() if previous is not None else None
        path = np.asarray(path_positions, dtype=np.float64)
        if path.ndim != 1 or path.size == 0 or not np.all(np.isfinite(path)):
            raise ValueError("the route filter needs at least one keyframe with a finite path position")
        self._rows = path.size
        order = np.argsort(path, kind="stable")
        sorted_path = path[order]
        spacing = np.diff(sorted_path)
        positive = spacing[spacing > 0]
        step = self.params.resolution_m or (float(np.median(positive)) if positive.size else 1.0)
        margin = self.params.off_map_cells
        extent = float(sorted_path[-1] - sorted_path[0])
        step = max(step, extent / max(MAX_CELLS - 2 * margin - 1, 1))
        self.resolution = step
        self.origin = float(sorted_path[0])
        on_map = math.floor(extent / step) + 1
        cells = on_map + 2 * margin
        self.centres = self.origin + step * (np.arange(cells) - margin)
        self._off = np.ones(cells, dtype=bool)  # [cells] True past the map's ends
        self._off[margin : margin + on_map] = False
        # [cells] exponent of the nearest keyframe's likelihood: 1 on the map, fading past its ends
        # (a place just past the last keyframe looks like it; one far past it like anything)
        past = np.maximum(np.maximum(margin - np.arange(cells), np.arange(cells) - (margin + on_map - 1)), 0)
        self._likeness = np.exp(-past / OFF_MAP_LIKENESS_CELLS)
        right = np.clip(np.searchsorted(sorted_path, self.centres), 1, max(path.size - 1, 1))
        left = right - 1
        if path.size == 1:
            nearest = np.zeros(cells, dtype=np.int64)
        else:
            nearest = np.where(np.abs(sorted_path[right] - self.centres) < np.abs(self.centres - sorted_path[left]),
                               right, left)  # fmt: skip
        self.cell_row = order[nearest]  # [cells] keyframe row of each grid cell
        # on a map in path order each row owns one run of cells, so a window is one slice of the grid
        self._runs = bool(np.all(np.diff(self.cell_row) >= 0))
        self._first_cell = np.searchsorted(self.cell_row, np.arange(path.size + 1)) if self._runs else None
        self.reset()
        if previous is not None:
            old_centres, old_belief = previous
            floor = self.params.kidnap_probability / max(old_belief.size, 1)
            self._set(np.interp(self.centres, old_centres, old_belief, left=floor, right=floor) + 1e-300)
            self._restore(learned)  # type: ignore[arg-type]

    def _learned(self) -> tuple:
        """What the filter learnt from past measurements (a grown map keeps it): the map-wide score
        statistics, each row's hubness, the fit averages of re-localization."""
        return self._background, self._row_typical, self._fit_fast, self._fit_slow, self._lost_share

    def _restore(self, learned: tuple) -> None:
        self._background, typical, self._fit_fast, self._fit_slow, self._lost_share = learned
        if typical is not None and self._background is not None:  # new rows: a typical candidate's score
            grown = np.full(self._rows, self._background[0])
            grown[: min(typical.size, self._rows)] = typical[: self._rows]
            typical = grown
        self._row_typical = typical

    def __len__(self) -> int:
        return self._rows

    @property
    def belief(self) -> np.ndarray:
        """Probability of each grid cell (sums to 1)."""
        return self._belief

    def reset(self) -> None:
        """No idea where we are: uniform over the route, a tenth of that past its ends (a robot that
        starts localizing is on the map more likely than not; a tenth still lets it be found there)."""
        prior = np.ones(self.centres.size)
        prior[self._off] = OFF_MAP_PRIOR
        self._set(prior)
        self._fit_fast = self._fit_slow = 0.0
        self._lost_share = 0.0
        self._background: tuple[float, float] | None = None  # map-wide (median, std) of scores
        self._row_typical: np.ndarray | None = None  # each row's average score in global measurements

    @property
    def off_map_share(self) -> float:
        """Share of the belief past the map's ends (the robot has driven beyond what is mapped)."""
        return float(self._belief[self._off].sum())

    @property
    def lost_share(self) -> float:
        """Share of the belief the last update spread uniformly because the measurements stopped
        fitting it (augmented MCL): 0 while they fit, towards 1 after a kidnapping."""
        return self._lost_share

    def narrow(self, path_position: float, stddev_m: float) -> None:
        """A pose prior (``initialpose``, GPS): multiply the belief by a Gaussian around it."""
        if not (math.isfinite(path_position) and math.isfinite(stddev_m) and stddev_m > 0):
            raise ValueError(f"a prior needs a finite path position and a positive std dev, got {path_position}, {stddev_m}")
        prior = np.exp(-0.5 * ((self.centres - path_position) / stddev_m) ** 2)
        if float(prior.sum()) <= 0.0:  # the prior lies far off the route: keep what we had
            return
        self._set(self._belief * prior + 1e-300)

    def predict(self, travelled_m: float) -> None:
        """Motion update: shift the belief by the odometry distance, blurred by its uncertainty."""
        params = self.params
        floor = params.motion_noise_min_m or 0.5 * self.resolution
        sigma = math.hypot(floor, params.motion_noise * abs(travelled_m)) / self.resolution
        shift = travelled_m / self.resolution
        low = math.floor(shift - KERNEL_SIGMAS * sigma)
        high = math.ceil(shift + KERNEL_SIGMAS * sigma)
        offsets = np.arange(low, high + 1, dtype=np.float64)
        kernel = np.exp(-0.5 * ((offsets - shift) / max(sigma, 1e-6)) ** 2)
        kernel /= kernel.sum()
        full = np.convolve(self._belief, kernel)  # full[n] = sum_m belief[m] kernel[n - m]
        size = self._belief.size
        moved = np.zeros_like(self._belief)
        start, stop = max(low, 0), min(size, full.size + low)  # cell j receives full[j - low]
        if start < stop:
            moved[start:stop] = full[start - low : stop - low]
        moved[0] += float(full[: max(-low, 0)].sum())  # what moved past the grid's ends stays at them
        moved[-1] += float(full[max(size - low, 0) :].sum())
        total = float(moved.sum())
        if total <= 1e-300:  # everything moved off the route's end: start over
            self.reset()
            return
        moved /= total
        self._set((1.0 - params.kidnap_probability) * moved + params.kidnap_probability / moved.size)

    def update(self, rows: np.ndarray | None, scores: np.ndarray, weight: float = 1.0) -> None:
        """Measurement update from the candidates' scores (lower = more similar); ``rows`` None
        means every row. Scores become z-values: against this query's median score (so rows not
        measured keep the likelihood of a typical candidate, whatever the query's overall level),
        less half of each row's hubness (how much better than the map's median it scored in past
        global measurements), in units of the last global measurement's spread (before the first,
        the scores' own spread).
        ``weight`` scales the gain: a sequence score repeats the evidence of the frames before it,
        so a sequence of N enters with weight 1/N (measured on Nordland: full weight loses the track)."""
        scores = np.asarray(scores, dtype=np.float64)
        if rows is None and scores.size > 1:
            self._background = (float(np.median(scores)), float(np.std(scores)))
            if self._row_typical is None:
                self._row_typical = scores.copy()
            else:
                self._row_typical += ROW_TYPICAL_RATE * (scores - self._row_typical)
        if self._background is None or self._background[1] <= 1e-12:
            z = standardised(scores)
        else:  # this query's own level (its median), each row's hubness, the map-wide spread
            median, spread = self._background
            typical = self._row_typical if rows is None else self._row_typical[rows]
            z = (scores - float(np.median(scores)) - 0.5 * (typical - median)) / spread
        likelihood = np.exp(-weight * self.params.measurement_gain * np.clip(z, -30.0, 30.0))
        cells = self._cells_of(rows)
        if isinstance(cells, slice):  # a window on a map in path order: touch its cells only
            posterior = self._belief
            factor = likelihood[self.cell_row[cells] - int(rows[0])]  # type: ignore[index]
            posterior[cells] *= factor ** self._likeness[cells]
        else:
            likelihood_rows = np.ones(self._rows)
            likelihood_rows[slice(None) if rows is None else np.asarray(rows, dtype=np.int64)] = likelihood
            posterior = self._belief * likelihood_rows[self.cell_row] ** self._likeness
        fit = float(posterior.sum())  # the measurement's expected likelihood under the belief
        self._set(posterior)
        if rows is None:  # only fits over the same candidates (every row) are comparable
            self._recover(fit)

    def _recover(self, fit: float) -> None:
        """Augmented MCL (Thrun et al., Probabilistic Robotics 8.3.5): a global measurement's fit to
        the belief (its expected likelihood) averaged fast and slow; when the fast average falls below
        the slow one the belief no longer explains what the camera sees, and that share of it is
        spread over the route, so the next global measurement can pull it to the new place."""
        params = self.params
        if params.recovery_fast <= 0.0:
            return
        if self._fit_slow == 0.0:  # start the averages once there is a track to lose
            if self.estimate()[2] > TRACK_SPREAD_CELLS * self.resolution:
                return
            self._fit_fast = self._fit_slow = fit
        self._fit_fast += params.recovery_fast * (fit - self._fit_fast)
        self._fit_slow += params.recovery_slow * (fit - self._fit_slow)
        self._lost_share = max(0.0, 1.0 - self._fit_fast / self._fit_slow) if self._fit_slow > 0 else 0.0
        if self._lost_share > 0.0:
            self._set((1.0 - self._lost_share) * self._belief + self._lost_share / self._belief.size)

    def _cells_of(self, rows: np.ndarray | None) -> slice | None:
        """The grid slice of a contiguous run of rows on a map in path order; None otherwise."""
        if rows is None or not self._runs or len(rows) == 0:
            return None
        first, last = int(rows[0]), int(rows[-1])
        if last - first + 1 != len(rows) or last < first:
            return None
        return slice(int(self._first_cell[first]), int(self._first_cell[last + 1]))  # type: ignore[index]

    def _set(self, belief: np.ndarray) -> None:
        total = float(belief.sum())
        if total > 0 and math.isfinite(total):
            belief /= total
            self._belief = belief
        else:
            self._belief = np.full(belief.size, 1.0 / belief.size)
        self._estimate: tuple[int, float, float] | None = None

    # --- reading the belief ---------------------------------------------------------------

    def peak_cell(self) -> int:
        return int(np.argmax(self._belief))

    def estimate(self) -> tuple[int, float, float]:
        """(keyframe row, path position, spread in metres) of the belief's peak. The spread is the
        half-width around the peak that holds 68 % of the belief (one standard deviation of a
        Gaussian): a second mode with a third of the belief widens it to that mode, while the
        uniform kidnap share spread thinly over the whole route does not. A peak past the map's
        ends reports the keyframe at that end."""
        if self._estimate is None:
            cell = self.peak_cell()
            cumulative = np.cumsum(self._belief)
            size = self._belief.size

            def held(half_width: int) -> float:
                hi = cumulative[min(cell + half_width, size - 1)]
                return float(hi - (cumulative[cell - half_width - 1] if cell - half_width > 0 else 0.0))

            low, high = 0, size  # binary search: the belief held grows with the half-width
            target = ONE_SIGMA_MASS * float(cumulative[-1])
            while low < high:
                middle = (low + high) // 2
                if held(middle) >= target:
                    high = middle
                else:
                    low = middle + 1
            self._estimate = (int(self.cell_row[cell]), float(self.centres[cell]), max(low, 0.5) * self.resolution)
        return self._estimate

    def peak_rms(self, sharpening: float = 1.0) -> float:
        """Root mean square distance (metres) from the belief's peak of the belief raised to the
        power ``sharpening`` (renormalised). 1: the whole belief, the spread of an unconfident one
        (the robot may be anywhere it says, the thin share spread over the route included).
        :data:`HELD_TRACK_SHARPENING` for a track the localizer trusts: the filter's measurement is
        deliberately weak (``measurement_gain`` 0.2, so a few aliased frames flatten the belief
        instead of losing the track), which makes its belief several times wider than the error of a
        held track; sharpened, the uniform floor and modes far below the peak vanish while a second
        place nearly as likely still counts. A flat belief gives the whole route's RMS."""
        if not (math.isfinite(sharpening) and sharpening > 0):
            raise ValueError(f"sharpening must be a positive number, got {sharpening}")
        belief = self._belief
        cell = self.peak_cell()
        weights = (belief / belief[cell]) ** sharpening  # relative to the peak: no underflow
        offsets = (np.arange(belief.size) - cell) * self.resolution
        return math.sqrt(float((weights * offsets**2).sum() / weights.sum()))

    def mass_of_rows(self, rows: np.ndarray, with_ends: bool = False) -> float:
        """Belief on the on-map grid cells whose nearest keyframe is one of ``rows``; ``with_ends``
        adds the cells past the map's ends beside those of the end keyframes among ``rows`` (a
        window at the map's end is where a robot just past it is searched for)."""
        rows = np.asarray(rows, dtype=np.int64)
        cells = self._cells_of(rows)
        if cells is not None:
            inside = self._belief[cells] if with_ends else self._belief[cells][~self._off[cells]]
            return float(inside.sum())
        wanted = np.zeros(self._rows, dtype=bool)
        wanted[rows] = True
        chosen = wanted[self.cell_row] if with_ends else wanted[self.cell_row] & ~self._off
        return float(self._belief[chosen].sum())

