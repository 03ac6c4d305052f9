"""Matching place responses: SAD baseline, score normalisation, sequence matching.

Orientation: ``(queries, references)``, higher score = better match. A sequence score at
query ``q`` and reference ``r`` is aligned at the *end* of the sequence: it sums the
single-bin scores ``S[q - k, r - k]`` for ``k = 0 .. L-1``, so it only uses bins already
seen — the offline and online matchers agree wherever the online one has warmed up.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

DEFAULT_SEQUENCE_LENGTH = 10
"""The matcher's sequence length (places, i.e. one-second bins) for a map that does not
store one (what ``lensd map import`` writes without ``--sequence-length``), and what
``lensd train`` stores by default: the one default, read through
:attr:`lensd.io.mapfile.PlaceMap.sequence_length` by the daemon, eval and teach alike."""
MAX_SEQUENCE_LENGTH = 600
"""Ten minutes of bins: a longer sequence is a mistake, not a setting."""


def stored_sequence_length(matching: dict) -> int:
    """The sequence length in a map's ``matching`` settings, or :data:`DEFAULT_SEQUENCE_LENGTH`
    when it has none. ValueError for one that is not an integer in 1..MAX_SEQUENCE_LENGTH."""
    raw = matching.get("sequence_length")
    if raw is None:
        return DEFAULT_SEQUENCE_LENGTH
    if isinstance(raw, bool) or not isinstance(raw, (int, np.integer)):
        raise ValueError(f"matching.sequence_length must be an integer, got {type(raw).__name__} {str(raw)[:40]!r}")
    if not 1 <= int(raw) <= MAX_SEQUENCE_LENGTH:
        raise ValueError(f"matching.sequence_length {int(raw)} is outside 1..{MAX_SEQUENCE_LENGTH}")
    return int(raw)


def sad_distance(query: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Sum of absolute differences between every query and reference frame (pixel-wise).

    ``query`` is (Q, ...) and ``reference`` (R, ...); frames are flattened. Returns a float64
    (Q, R) distance matrix. Chunked so 10^3 x 10^3 frames of 10^4 pixels stay in memory.
    """
    q = np.asarray(query, dtype=np.float64).reshape(len(query), -1)
    r = np.asarray(reference, dtype=np.float64).reshape(len(reference), -1)
    if q.shape[1] != r.shape[1]:
        raise ValueError(f"query frames have {q.shape[1]} pixels, references {r.shape[1]}")
    out = np.empty((len(q), len(r)))
    step = max(1, int(2**24 // max(1, r.size)))
    for i in range(0, len(q), step):
        out[i : i + step] = np.abs(q[i : i + step, None, :] - r[None, :, :]).sum(axis=2)
    return out


def standardise_rows(scores: np.ndarray) -> np.ndarray:
    """Z-score each query's row across references.

    Why: sequence matching adds bins together, and without this a bin with many spikes (a
    busy, fast second of driving) outweighs quiet bins whatever their content. A row with
    no spread (no spikes at all) becomes all zeros: it votes for nobody.
    """
    s = np.asarray(scores, dtype=np.float64)
    mu = s.mean(axis=-1, keepdims=True)
    sd = s.std(axis=-1, keepdims=True)
    return np.divide(s - mu, sd, out=np.zeros_like(s), where=sd > 1e-12)


def place_scores(
    counts: np.ndarray,
    place_mean: np.ndarray | None = None,
    place_std: np.ndarray | None = None,
) -> np.ndarray:
    """Turn output spike counts (..., P) into match scores (higher = better).

    With calibration (each place neuron's mean and spread of response over the mapping
    traverse, stored in the map) a neuron that fires for everything stops winning every
    query: its count is measured against its own usual response. Then each bin is
    standardised across places (:func:`standardise_rows`). Works on one bin (P,) or many.
    """
    c = np.asarray(counts, dtype=np.float64)
    if place_mean is not None:
        c = c - np.asarray(place_mean, dtype=np.float64)
    if place_std is not None:
        c = c / np.maximum(np.asarray(place_std, dtype=np.float64), 1e-6)
    return standardise_rows(c)


def sequence_match(scores: np.ndarray, length: int) -> np.ndarray:
    """Offline sequence matching, as the paper: an identity kernel of ``length`` L.

    Valid region only: returns (Q - L + 1, R - L + 1) mean scores, row ``i`` belonging to
    query ``i + L - 1`` and column ``j`` to reference ``j + L - 1`` (end-aligned), so
    compare it with ``truth[L-1:, L-1:]``.
    """
    s = np.asarray(scores, dtype=np.float64)
    if length < 1:
        raise ValueError(f"sequence length must be >= 1, got {length}")
    q, r = s.shape
    if length > min(q, r):
        raise ValueError(f"sequence length {length} exceeds the matrix {s.shape}")
    out = np.zeros((q - length + 1, r - length + 1))
    for k in range(length):
        out += s[k : q - length + 1 + k, k : r - length + 1 + k]
    return out / length


@dataclass(frozen=True)
class Match:
    """One bin's sequence-matched answer."""

    place: int  # best reference place
    score: float  # its sequence score (mean per bin)
    margin: float  # best minus runner-up score (outside the best's neighbourhood)
    top_k: list[tuple[int, float]]
    warming_up: bool  # fewer bins seen than the sequence length
    bins: int  # bins that went into this sequence (<= length)


class OnlineMatcher:
    """Causal, sliding sequence matcher: one score vector in, one answer out, per bin.

    It keeps the last L score vectors (a ring) and the running diagonal sums, so a bin
    costs O(L x R). From the very first bin it answers with the sequence it has; until L
    bins are in, ``warming_up`` is set and the score is the mean over the bins it has.
    References near the start of the map, whose diagonal runs off the map's beginning,
    count the missing bins as 0 — the expected score of a non-match once scores are
    standardised — rather than averaging the few that fit, which would let short, noisy
    diagonals win.
    ``score_matrix`` reproduces, bin by bin, what :func:`sequence_match` computes offline.
    """

    def __init__(self, n_places: int, length: int, top_k: int = 5, exclusion: int = 2):
        if n_places < 1:
            raise ValueError("a matcher needs at least one place")
        if length < 1:
            raise ValueError(f"sequence length must be >= 1, got {length}")
        self.n_places = int(n_places)
        self.length = int(length)
        self.top_k = max(1, min(int(top_k), self.n_places))
        self.exclusion = int(exclusion)
        self.reset()

    def reset(self) -> None:
        """Forget every bin (a new map, or the robot was moved)."""
        self._ring = np.zeros((self.length, self.n_places))
        self._seen = 0

    def forget_sequence(self) -> None:
        """Forget where the robot was (the device restarted, the robot was moved) but keep
        what the matcher learnt of the map and the world. Here: everything, as :meth:`reset`."""
        self.reset()

    @property
    def bins_seen(self) -> int:
        return self._seen

    kind = "diagonal"

    def push_scores(self, scores: np.ndarray, activity: float | None = None) -> np.ndarray:
        """Add one bin's single-bin scores (R,); return the sequence scores (R,).
        ``activity`` is accepted for the matchers' common interface and not used."""
        s = np.asarray(scores, dtype=np.float64)
        if s.shape != (self.n_places,):
            raise ValueError(f"expected {self.n_places} scores, got shape {s.shape}")
        self._ring[self._seen % self.length] = s
        self._seen += 1
        n = min(self._seen, self.length)
        total = np.zeros(self.n_places)
        for k in range(min(n, self.n_places)):  # the bin of k steps ago votes via place r - k
            row = self._ring[(self._seen - 1 - k) % self.length]
            total[k:] += row[: self.n_places - k]
        return total / n

    def push(self, scores: np.ndarray, activity: float | None = None) -> Match:
        """Add one bin's scores and return the best place with its margin and top-k."""
        seq = self.push_scores(scores, activity)
        return self.decide(seq)

    def decide(self, seq: np.ndarray) -> Match:
        order = np.argsort(-seq, kind="stable")
        best = int(order[0])
        far = np.abs(order - best) > self.exclusion
        runner = seq[order[far][0]] if far.any() else seq[best]
        top = order[: self.top_k]
        return Match(
            place=best,
            score=float(seq[best]),
            margin=float(seq[best] - runner),
            top_k=[(int(i), float(seq[i])) for i in top],
            warming_up=self._seen < self.length,
            bins=min(self._seen, self.length),
        )

    def score_matrix(self, scores: np.ndarray, activity: np.ndarray | None = None) -> np.ndarray:
        """Run a whole (Q, R) score matrix through the matcher; (Q, R) sequence scores."""
        self.reset()
        act = [None] * len(scores) if activity is None else activity
        return np.stack([self.push_scores(row, a) for row, a in zip(np.asarray(scores), act)])


#: A query bin is held as standing still when its place-layer spike total is at most this
#: quantile of the map traverse's bins: quieter than 99 % of the drive the map was made from,
#: which the robot never is while it drives the route. Map bins at or below that level (the
#: map traverse's own stops or dullest seconds) make no state of the flexible matcher.
#: A quantile rather than the single quietest bin (round 1: 1.1 x the minimum): one outlier
#: second set the gate there, far below the stops of a query (Brisbane: the quietest map bin
#: is at 0.06 x the median, the 1 % quantile at 0.13 x; a query stop at 0.002-0.1 x).
#: Chosen on tools/bench_accuracy.py over every route (0.5-3 % measured, README).
GATE_QUANTILE = 0.01
#: Largest place step per bin the flexible matcher allows (the query up to 4x map speed).
MAX_STEP = 4
#: The speed prior's starting belief, as a cost per place of departing from one place per
#: bin in units of the z-scored single-bin score (so independent of the route's count scale);
#: it is worth only ``PRIOR_BINS`` bins of evidence and is replaced by the query's own steps.
STEP_COST = 0.5
#: How many bins of evidence the starting belief is worth (Dirichlet pseudo-counts).
PRIOR_BINS = 5.0
#: Forgetting factor per counted step: the speed prior remembers about 1/(1 - DECAY) = 50
#: steps, so it follows a robot that changes its pace over a minute, not over a second.
DECAY = 0.98
#: A bin's answer is confident (its step counts, its score is a match-score sample) when its
#: margin exceeds this many standard deviations of the bin's sequence scores.
CONFIDENT_MARGIN = 0.5
#: Match-score (mu) samples kept for the running median, and the number needed before the
#: median replaces the starting value.
MU_WINDOW, MU_MIN = 50, 5
#: Starting value of mu, the mean z-score of a true match, before the query has given any:
#: what the benchmark's routes show at one bin (1.4-2.6, Brisbane and the synthetic street).
MU_START = 1.75


class SpeedPrior:
    """The flexible matcher's step costs, estimated online from the query itself.

    Model: the query advances ``k`` map places per bin with probability ``p_k``; a true
    match's z-scored single-bin score has mean ``mu`` (non-matches 0, both of unit spread).
    Then a path's log-likelihood ratio is ``mu * sum(scores) + sum(log p_step)``, i.e. in
    score units ``sum(scores) - sum(cost_step)`` with

        cost_k = (log max_j p_j - log p_k) / mu.

    ``p`` is the posterior mean of a Dirichlet: ``PRIOR_BINS`` pseudo-counts shaped as the
    starting belief (``STEP_COST * |k - 1|`` at ``MU_START``) plus the steps between
    consecutive confident answers, exponentially forgotten (``DECAY``); ``mu`` is the running
    median of the single-bin score at confident answers. A steady drive piles its counts on
    k = 1 and the costs of other steps grow (towards the diagonal matcher, which is what a
    steady traverse wants); a query at twice the map's pace makes k = 2 as cheap as k = 1.
    Nothing here is a property of one route: the counts and mu come from the query, the
    starting belief is outweighed after a few confident bins.
    """

    def __init__(self, max_step: int = 4, start_cost: float = STEP_COST, prior_bins: float = PRIOR_BINS,
                 decay: float = DECAY, mu_start: float = MU_START):
        self.max_step = int(max_step)
        self.decay = float(decay)
        self.mu_start = float(mu_start)
        base = np.exp(-self.mu_start * float(start_cost) * np.abs(np.arange(self.max_step + 1) - 1.0))
        self.pseudo = float(prior_bins) * base / base.sum()
        self.reset()

    def reset(self) -> None:
        self.counts = np.zeros(self.max_step + 1)
        self._mus: list[float] = []

    @property
    def mu(self) -> float:
        if len(self._mus) < MU_MIN:
            return self.mu_start
        return max(float(np.median(self._mus[-MU_WINDOW:])), 0.25)

    def probabilities(self) -> np.ndarray:
        h = self.pseudo + self.counts
        return h / h.sum()

    def costs(self) -> np.ndarray:
        lp = np.log(self.probabilities())
        return (lp.max() - lp) / self.mu

    def observe(self, step: int | None, match_score: float) -> None:
        """One confident answer: its single-bin score and the step from the previous
        confident answer (None when the previous bin was not confident)."""
        self._mus.append(float(match_score))
        if len(self._mus) > 2 * MU_WINDOW:
            del self._mus[:-MU_WINDOW]
        if step is not None:
            self.counts *= self.decay
            if 0 <= step <= self.max_step:
                self.counts[step] += 1.0


def activity_gate(place_activity: np.ndarray | None) -> tuple[float, np.ndarray | None]:
    """The gate level and the usable map bins from the map traverse's place-layer totals.

    ``place_activity`` (P,) is the place layer's spike total in each bin of the traverse the
    map was made from (stored at training time, calibration ``place_activity``). Returns
    ``(gate, usable)``: query bins with a total <= gate are held; ``usable`` marks the map
    bins above it. Without the array (older maps) nothing is gated.
    """
    if place_activity is None or len(place_activity) == 0:
        return 0.0, None
    a = np.asarray(place_activity, dtype=np.float64)
    gate = float(np.quantile(a, GATE_QUANTILE))
    usable = a > gate
    if usable.sum() < max(2, len(a) // 2):  # a degenerate traverse: gate nothing
        return 0.0, None
    return gate, usable


class FlexibleMatcher:
    """Causal sequence matcher that follows speed changes and stops.

    Per bin it finds the best monotone path through the last L (non-held) bins' single-bin
    scores, advancing 0..``max_step`` places per bin at a cost per step size, and scores
    each place by the mean score of the best path ending there (minus its step costs). A
    dynamic programme over the window: O(L x R x steps) per bin, vectorised over places.
    Paths may enter the window from before the map's start with score 0, as the diagonal
    matcher counts missing bins.

    Step costs: by default (``step_cost=None``) they are the :class:`SpeedPrior`'s, learnt
    online from the query's own confident answers (how fast it drives relative to the map,
    in units of its own match scores); a number fixes them to ``step_cost * |step - 1|``
    (one place per bin free, so a traverse at the map's pace loses nothing against the
    diagonal).

    Standing still: a bin whose activity (the place layer's spike total, what the chip
    reads out) is at or below ``gate`` is *held*: it is not pushed, and the previous answer
    stands (a stopped robot stays where it was). Map bins not ``usable`` (stops in the map
    traverse) are left out of the path, so passing them costs no step; they are never the
    answer. Same interface as :class:`OnlineMatcher`.
    """

    kind = "flexible"

    def __init__(self, n_places: int, length: int, top_k: int = 5, exclusion: int = 2, *,
                 max_step: int = MAX_STEP, step_cost: float | None = None, gate: float = 0.0,
                 usable: np.ndarray | None = None):
        if n_places < 1:
            raise ValueError("a matcher needs at least one place")
        if length < 1:
            raise ValueError(f"sequence length must be >= 1, got {length}")
        if max_step < 1:
            raise ValueError(f"max_step must be >= 1, got {max_step}")
        self.n_places = int(n_places)
        self.length = int(length)
        self.top_k = max(1, min(int(top_k), self.n_places))
        self.exclusion = int(exclusion)
        self.max_step = int(max_step)
        self.step_cost = None if step_cost is None else float(step_cost)
        self.gate = float(gate)
        if usable is None:
            usable = np.ones(self.n_places, bool)
        usable = np.asarray(usable, bool)
        if usable.shape != (self.n_places,) or not usable.any():
            raise ValueError("usable must mark at least one of the map's places")
        self._cols = np.nonzero(usable)[0]
        self.speed = SpeedPrior(self.max_step) if self.step_cost is None else None
        self.reset()

    def reset(self) -> None:
        self._ring = np.zeros((self.length, len(self._cols)))
        self._seen = 0
        self._last: np.ndarray | None = None
        self._prev_best: int | None = None
        self.held = 0
        if self.speed is not None:
            self.speed.reset()
        self._cost = self.costs()

    forget_sequence = OnlineMatcher.forget_sequence  # the speed prior restarts too: a new drive's pace

    def costs(self) -> np.ndarray:
        """The cost of each step size 0..max_step, in score units, as used for the next bin."""
        if self.speed is None:
            return self.step_cost * np.abs(np.arange(self.max_step + 1) - 1.0)
        return self.speed.costs()

    @property
    def bins_seen(self) -> int:
        return self._seen

    def push_scores(self, scores: np.ndarray, activity: float | None = None) -> np.ndarray:
        s = np.asarray(scores, dtype=np.float64)
        if s.shape != (self.n_places,):
            raise ValueError(f"expected {self.n_places} scores, got shape {s.shape}")
        if activity is not None and activity <= self.gate and self.gate > 0:
            self.held += 1
            if self._last is not None:
                return self._last
            return np.zeros(self.n_places)
        sc = s[self._cols]
        self._ring[self._seen % self.length] = sc
        self._seen += 1
        n = min(self._seen, self.length)
        r, m = len(self._cols), self.max_step
        pad = np.zeros(r + m)  # D shifted right by m: index m + i is place i; 0..m-1 off the map
        d = self._ring[(self._seen - n) % self.length].copy()
        if n > 1:
            # P[k, i] = D[i - k]: a strided view of the padded D, one row per step size
            view = np.lib.stride_tricks.as_strided(pad[m:], shape=(m + 1, r), strides=(-pad.strides[0], pad.strides[0]))
            cost = self._cost[:, None]
            buf = np.empty((m + 1, r))
            for j in range(n - 2, -1, -1):
                pad[m:] = d
                np.subtract(view, cost, out=buf)
                buf.max(axis=0, out=d)
                d += self._ring[(self._seen - 1 - j) % self.length]
        out = np.full(self.n_places, float(d.min()) / n - 1.0)
        out[self._cols] = d / n
        self._last = out
        if self.speed is not None:
            self._learn(out, sc, n)
        return out

    def _learn(self, seq: np.ndarray, sc: np.ndarray, n: int) -> None:
        """Feed the speed prior from this bin's answer if it is confident (full window,
        margin over the runner-up outside the exclusion zone > CONFIDENT_MARGIN x spread)."""
        j = int(np.argmax(seq[self._cols]))
        best = int(self._cols[j])
        if n < self.length:
            self._prev_best = None
            return
        lo, hi = max(0, best - self.exclusion), best + self.exclusion + 1
        runner = max(seq[:lo].max(initial=-np.inf), seq[hi:].max(initial=-np.inf))
        sd = float(seq.std())
        ok = np.isfinite(runner) and sd > 0 and seq[best] - runner > CONFIDENT_MARGIN * sd
        if ok:
            prev = self._prev_best
            step = None if prev is None else int(np.searchsorted(self._cols, best) - np.searchsorted(self._cols, prev))
            self.speed.observe(step, float(sc[j]))
            self._cost = self.speed.costs()
        self._prev_best = best if ok else None

    def push(self, scores: np.ndarray, activity: float | None = None) -> Match:
        return self.decide(self.push_scores(scores, activity))

    decide = OnlineMatcher.decide

    def score_matrix(self, scores: np.ndarray, activity: np.ndarray | None = None) -> np.ndarray:
        self.reset()
        act = [None] * len(scores) if activity is None else activity
        return np.stack([self.push_scores(row, a) for row, a in zip(np.asarray(scores), act)])


class PaceFilter:
    """Forward filter of an HMM over places (Hansen & Browning, IROS 2014): the belief of
    where the robot is, and how well a pace model predicted each new bin.

    Hidden state: the place. Transition: advance ``k`` places per bin with probability
    ``p[k]`` (the diagonal hypothesis: ``p = [0, 1]``) or, with probability ``eps``, to
    anywhere on the map (relocalisation: without it one stop the gate missed would misalign
    the diagonal hypothesis for good). Emission, in the units of the z-scored single-bin
    scores: a true match scores ``mu`` on average, every other place 0, both of unit
    spread, so the log likelihood ratio of place ``r`` against "no place" is
    ``mu * s[r] - mu**2 / 2``. :meth:`update` returns the log predictive likelihood of the
    bin under the model, ``log sum_r prior(r) exp(mu s[r] - mu^2/2)``: the evidence for
    this pace. O(R x len(p)) per bin.
    """

    def __init__(self, n_places: int, eps: float):
        self.n_places = int(n_places)
        self.eps = float(eps)
        self.reset()

    def reset(self) -> None:
        self.belief = np.full(self.n_places, 1.0 / self.n_places)

    def update(self, scores: np.ndarray, p: np.ndarray, mu: float) -> float:
        b = self.belief
        pred = np.zeros(self.n_places)
        for k, pk in enumerate(p):
            if pk > 0 and k < self.n_places:
                pred[k:] += pk * (b if k == 0 else b[:-k])  # past the map's end: gone
        tot = pred.sum()
        pred = (1.0 - self.eps) * (pred / tot if tot > 0 else np.full(self.n_places, 1.0 / self.n_places)) \
            + self.eps / self.n_places
        ll = mu * np.asarray(scores, dtype=np.float64)
        top = float(ll.max())
        post = pred * np.exp(ll - top)
        z = float(post.sum())
        self.belief = post / z
        return top - 0.5 * mu * mu + float(np.log(z))


def fixed_share_step(w: float, ll_a: float, ll_b: float, switch: float) -> tuple[float, float]:
    """One bin of a two-hypothesis fixed-share posterior (Herbster & Warmuth 1998).

    ``w``: the posterior of hypothesis *a* after the last bin; ``ll_a`` / ``ll_b``: each
    hypothesis's log predictive likelihood of this bin. Returns ``(posterior, log_c)``: *a*'s
    probability after this bin (its prior lets either hypothesis take over at ``switch`` per
    bin; then Bayes' rule) and the log predictive likelihood of the bin under the mixture."""
    prior = (1.0 - switch) * w + switch * 0.5
    lo = np.log(prior) - np.log1p(-prior) + (ll_a - ll_b)  # Bayes' rule on the log odds
    post = float(1.0 / (1.0 + np.exp(-np.clip(lo, -50.0, 50.0))))
    log_c = float(np.logaddexp(np.log(prior) + ll_a, np.log1p(-prior) + ll_b))
    return post, log_c


class PlaceBackground:
    """Each place's usual single-bin score over every bin seen so far, the map traverse's and
    the query's, and each new bin's scores measured against it.

    Why: the map's calibration (``place_mean`` / ``place_std``) measures every place neuron
    against its own response over the map traverse, so that a neuron that fires for
    everything stops winning. A query driven in other conditions (light, a lateral offset,
    another sensor's noise) makes *other* places score high in every bin, and a sequence
    score adds that bias up L times. This continues the calibration over the query, online.
    Each place's mean score pools the map traverse's bins (``prior_bins``, one per place: in
    these z-scored units they average 0 by construction) with the query's driving bins, each
    of those weighted by the probability that the robot is *not* at that place (given by the
    matcher, so that where the robot is — a slow crawl, a stop the gate missed — does not
    lower that place's own score). The mean is then shrunk by empirical Bayes, by
    ``tau² / (tau² + sigma²)``: ``sigma²`` the sampling variance the pooled mean would have
    if no place were biased, ``tau²`` the spread of the places' means beyond it. Where no
    place is biased the offsets stay near 0 and the scores pass nearly unchanged. Nothing in
    it is set per route. No forgetting: a place's usual score is a property of its neuron and the
    world, which each pass of the route samples once. O(R) per bin.
    """

    def __init__(self, n_places: int, prior_bins: float | None = None):
        self.n_places = int(n_places)
        self.prior_bins = float(self.n_places if prior_bins is None else prior_bins)
        if self.n_places < 1 or self.prior_bins <= 0:
            raise ValueError(f"need at least one place and prior bins > 0, got {n_places}, {prior_bins}")
        self.reset()

    def reset(self) -> None:
        self.weight = np.zeros(self.n_places)
        self._sum = np.zeros(self.n_places)
        self._sum_sq = np.zeros(self.n_places)
        self.bins = 0  # query bins added

    def offsets(self) -> np.ndarray:
        """Each place's bias, as :meth:`apply` subtracts it: its pooled mean, shrunk."""
        w = self.weight
        if self.bins < 2:
            return np.zeros(self.n_places)
        total = self.prior_bins + w
        mean = self._sum / total  # pooled with the map traverse's bins
        n = np.maximum(w, 1e-12)
        # a score's spread about its place's mean, pooled over places
        spread = max(float(np.sum(self._sum_sq - self._sum ** 2 / n)) / max(float(w.sum()) - self.n_places, 1.0), 0.0)
        # the pooled mean's sampling variance where no place is biased (at most: a bin weighs <= 1)
        sigma2 = spread * w / total ** 2
        tau2 = max(float(np.var(mean)) - float(np.mean(sigma2)), 0.0)
        return mean * (tau2 / (tau2 + sigma2)) if tau2 > 0 else np.zeros(self.n_places)

    def apply(self, scores: np.ndarray) -> np.ndarray:
        """The bin's scores against every place's usual score so far, standardised across places."""
        return standardise_rows(np.asarray(scores, dtype=np.float64) - self.offsets())

    def update(self, scores: np.ndarray, here: np.ndarray) -> None:
        """Add a driving bin's scores (as given to :meth:`apply`), each place's weighted by the
        probability that the robot is not there (``1 - here``)."""
        s = np.asarray(scores, dtype=np.float64)
        w = 1.0 - np.clip(np.asarray(here, dtype=np.float64), 0.0, 1.0)
        if not (np.all(np.isfinite(s)) and np.all(np.isfinite(w))):
            return  # sums kept for months: one bad row must not poison them for good
        self.weight += w
        self._sum += w * s
        self._sum_sq += w * s * s
        self.bins += 1


class PacedMatcher:
    """The teach pace unless the query earns a change: an evidence-weighted choice between
    two hypotheses — the *diagonal* one (one map place per driving bin, the pace the map was
    taught at) and the *flexible* one (:class:`FlexibleMatcher`: 0..``max_step`` places per
    bin, its step costs learnt online by the speed prior).

    Both share the activity gate of the map traverse (:func:`activity_gate`): a held bin
    (a stop) is pushed to neither and the previous answer stands; map bins not ``usable``
    are skipped by both, so the diagonal hypothesis is "one usable place per driving bin".
    Each hypothesis runs a :class:`PaceFilter` over the usable places — the diagonal one
    with ``p = [0, 1]``, the flexible one with its speed prior's step probabilities — which
    scores every bin by how well that hypothesis predicted it (log predictive likelihood).
    The posterior probability ``w`` of the flexible hypothesis follows Bayes' rule with a
    fixed-share switch (Herbster & Warmuth 1998: either hypothesis may take over at a rate
    ``switch`` per bin). The diagonal's sequence score sums the last L driving bins at one
    place per bin, so it is the answer only where the diagonal hypothesis held over that
    whole window: where the posterior probability that it held in every one of those bins,
    given every bin so far (:meth:`window_probability`), is at least 1/2 (ties go to the
    diagonal); anywhere else the flexible matcher's sequence scores, whose paths can change
    pace inside the window, answer. The diagonal predicts a drive at the teach pace more
    sharply than any spread of steps can, so there it keeps the answer; a speed change or a
    stop the gate missed makes its predictions fail and hands over to the flexible one
    until the window's later bins have shown the diagonal holding again. That probability
    is the two-state chain's smoothed one over the window, not the filtered one of each bin:
    a few bins that the flexible hypothesis predicted better (the true place scoring low in a
    changed scene) raise the flexible posterior for a while, and the bins after them, which
    the diagonal predicts again, count against that too.

    Where the quantities come from: the step probabilities and ``mu`` (a true match's mean
    z-score, the emission model's) are the flexible matcher's speed prior's, learnt online
    from the query's confident answers; the switch rate is the speed prior's forgetting
    rate (``1 - DECAY``: the pace is taken to change on the timescale the speed prior
    remembers, ~50 bins); the relocalisation probability ``eps`` is one place's worth per
    bin (1 / the map's usable places); gate and usable bins are the map traverse's. Even
    prior odds at the start. Both hypotheses read each bin's scores against every place's
    usual score so far (:class:`PlaceBackground`, ``background``; on by default), weighted by
    where the matcher places the robot (:meth:`_here`). Same interface as
    :class:`OnlineMatcher`; a bin costs the flexible matcher's DP plus O(L x R) for the
    diagonal and O(R x steps) for the filters.
    """

    kind = "paced"

    def __init__(self, n_places: int, length: int, top_k: int = 5, exclusion: int = 2, *,
                 max_step: int = MAX_STEP, gate: float = 0.0, usable: np.ndarray | None = None,
                 switch: float = 1.0 - DECAY, background: bool = True):
        self.flexible = FlexibleMatcher(n_places, length, top_k=top_k, exclusion=exclusion, max_step=max_step,
                                        gate=gate, usable=usable)
        self._cols = self.flexible._cols
        self.diagonal = OnlineMatcher(len(self._cols), length, top_k=top_k, exclusion=exclusion)
        self.n_places, self.length = self.flexible.n_places, self.flexible.length
        self.top_k, self.exclusion, self.gate = self.flexible.top_k, self.flexible.exclusion, self.flexible.gate
        if not 0.0 < switch < 1.0:
            raise ValueError(f"switch must be in (0, 1), got {switch}")
        self.switch = float(switch)
        eps = 1.0 / len(self._cols)
        self._f_diag, self._f_flex = PaceFilter(len(self._cols), eps), PaceFilter(len(self._cols), eps)
        self.background = PlaceBackground(self.n_places) if background else None
        self.reset()

    def reset(self) -> None:
        self.forget_sequence()
        if self.background is not None:
            self.background.reset()

    def forget_sequence(self) -> None:
        """Everything but the place background: each place's usual score belongs to its
        neuron and the world, which a device restart or a moved robot does not change."""
        self.flexible.reset()
        self.diagonal.reset()
        self._f_diag.reset()
        self._f_flex.reset()
        self.w_flexible = 0.5
        self.chose_flexible = 0  # bins answered by the flexible hypothesis (status, benchmarks)
        self._last: np.ndarray | None = None
        # per driving bin: log of how much better the diagonal predicted it than the mixture
        # did (log e_d - log c); and the log posterior of the diagonal after each bin, the
        # first entry the even prior odds before any bin
        self._diagonal_gain: deque[float] = deque(maxlen=self.length)
        self._log_p_diagonal: deque[float] = deque([math.log(0.5)], maxlen=self.length + 1)

    @property
    def bins_seen(self) -> int:
        return self.flexible.bins_seen

    @property
    def held(self) -> int:
        return self.flexible.held

    @property
    def _seen(self) -> int:  # decide()'s warming_up
        return self.flexible._seen

    def push_scores(self, scores: np.ndarray, activity: float | None = None) -> np.ndarray:
        raw = np.asarray(scores, dtype=np.float64)
        s = raw if self.background is None else self.background.apply(raw)
        speed = self.flexible.speed
        mu, p_flex = speed.mu, speed.probabilities()  # the flexible hypothesis before this bin
        held_before = self.flexible.held
        seq_f = self.flexible.push_scores(s, activity)
        if self.flexible.held > held_before:  # a stop: the answer stands
            return self._last if self._last is not None else np.zeros(self.n_places)
        sc = s[self._cols]
        d = self.diagonal.push_scores(self._diagonal_scores(sc, activity, seq_f))
        ll_d = self._f_diag.update(sc, np.array([0.0, 1.0]), mu)
        ll_f = self._f_flex.update(sc, p_flex, mu)
        self.w_flexible, log_c = fixed_share_step(self.w_flexible, ll_f, ll_d, self.switch)
        self._diagonal_gain.append(ll_d - log_c)
        self._log_p_diagonal.append(math.log(max(1.0 - self.w_flexible, 1e-300)))
        # the diagonal's score spans the last min(L, bins driven) bins: it answers only if it
        # (probably) held in every one of them
        if self.window_probability() < 0.5:
            self.chose_flexible += 1
            out = seq_f
        else:
            out = np.full(self.n_places, float(d.min()) - 1.0)
            out[self._cols] = d
        if self.background is not None:
            self.background.update(raw, self._here(out))
        self._last = out
        return out

    def window_probability(self) -> float:
        """The posterior probability that the diagonal hypothesis held in every one of the
        last ``n = min(L, bins driven)`` driving bins, given every bin so far.

        In the fixed-share chain a hypothesis stays with probability ``1 - switch/2`` per bin.
        With ``P0`` the (filtered) posterior of the diagonal before the window, ``e_d(t)`` the
        diagonal filter's predictive likelihood of bin ``t`` and ``c(t)`` the mixture's::

            P = (P0 (1 - switch/2) + (1 - P0) switch/2) (1 - switch/2)^(n-1) prod_t e_d(t) / c(t)

        O(L) per bin; 1/2 before any bin (the even prior odds)."""
        n = len(self._diagonal_gain)
        if n == 0:
            return 0.5
        stay = 1.0 - 0.5 * self.switch
        p0 = math.exp(self._log_p_diagonal[-n - 1])
        lp = math.log(p0 * stay + (1.0 - p0) * (1.0 - stay)) + (n - 1) * math.log(stay) + math.fsum(self._diagonal_gain)
        return math.exp(min(lp, 0.0))

    def _here(self, out: np.ndarray) -> np.ndarray:
        """Where the robot is now, per place (0..1): both hypotheses' beliefs, mixed by their
        posterior, and certainly the places the matcher answers (its answer and the places
        within ``exclusion`` of it, what :meth:`decide` counts as the same match). The filters
        can only move forward, so on a slow crawl their belief runs ahead of a place the
        robot is still at; the answer does not."""
        here = np.zeros(self.n_places)
        here[self._cols] = self.w_flexible * self._f_flex.belief + (1.0 - self.w_flexible) * self._f_diag.belief
        j = int(np.argmax(out))
        here[max(0, j - self.exclusion):j + self.exclusion + 1] = 1.0
        return here

    def _diagonal_scores(self, scores: np.ndarray, activity: float | None, flexible: np.ndarray) -> np.ndarray:
        """What the diagonal hypothesis sums for this driving bin: the usable places' single-bin
        scores. A variant may add evidence that only the teach pace makes valid (it is given
        the bin's activity and the flexible matcher's sequence scores for this bin);
        ``tools/bench_pace_level.py`` measures one."""
        return scores

    def push(self, scores: np.ndarray, activity: float | None = None) -> Match:
        return self.decide(self.push_scores(scores, activity))

    decide = OnlineMatcher.decide

    def score_matrix(self, scores: np.ndarray, activity: np.ndarray | None = None) -> np.ndarray:
        self.reset()
        act = [None] * len(scores) if activity is None else activity
        return np.stack([self.push_scores(row, a) for row, a in zip(np.asarray(scores), act)])


MATCHER_KINDS = ("diagonal", "flexible", "paced")


def matcher_for_map(m, *, kind: str = "auto", length: int = 0, top_k: int = 5, numerics: str = "chip",
                    step_cost: float | None = None):
    """The one constructor of a map's online matcher (daemon, ``lensd eval``, benchmarks).

    ``kind`` "auto" takes the map's own choice (``matching.kind``; maps without one:
    diagonal); ``length`` 0 takes the map's sequence length. The flexible matcher's gate
    and usable map bins come from the map's ``place_activity`` calibration
    (:func:`activity_gate`), i.e. from the map traverse itself; its step costs from the
    query (:class:`SpeedPrior`) unless ``step_cost`` fixes them.
    """
    if kind == "auto":
        kind = str(m.matching.get("kind", "diagonal"))
    if kind not in MATCHER_KINDS:
        raise ValueError(f"matcher kind must be one of {MATCHER_KINDS} or 'auto', got {kind!r}")
    length = int(length) or m.sequence_length
    from lensd.core import experiences

    places = experiences.n_places(m)
    if kind == "diagonal":
        return OnlineMatcher(places, length, top_k=top_k)
    prefix = "" if numerics == "chip" else "float_"
    act = m.calibration.get(prefix + "place_activity")
    if act is not None and experiences.experience_of(m) is not None and len(act) == len(m.places):
        act = experiences.merge(m, np.asarray(act, dtype=np.float64))  # a place is as usable as its best experience
    gate, usable = activity_gate(act)
    if kind == "paced":
        return PacedMatcher(places, length, top_k=top_k, gate=gate, usable=usable)
    return FlexibleMatcher(places, length, top_k=top_k, gate=gate, usable=usable, step_cost=step_cost)
