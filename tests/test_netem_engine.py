"""Virtual-time statistical tests of the sans-IO impairment engine against netem's definitions.

Every test feeds >= 10,000 packets with fixed seeds through :class:`ImpairmentEngine` in virtual time (no
sockets, no clock). Tolerances are a few standard errors of the estimate (stated per test), so a wrong
implementation fails while the fixed seed keeps the test deterministic.
"""

from __future__ import annotations

import itertools
import math
from statistics import NormalDist, fmean, pstdev

import numpy as np
import pytest

from netem_profiles.engine import ImpairmentEngine
from netem_profiles.spec import parse_netem

N = 20_000


def run(spec_text: str, n: int = N, *, interval: float = 0.001, size: int = 100, seed: int = 1):
    eng = ImpairmentEngine(parse_netem(spec_text), seed=seed)
    verdicts = [eng.submit(k * interval, size) for k in range(n)]
    return eng, verdicts


def delays(verdicts, interval=0.001):
    return [v.departures[0] - k * interval for k, v in enumerate(verdicts) if v.departures]


def se_sd(x) -> float:
    """Standard error of the sample standard deviation (uses the sample 4th moment; fine for any law)."""
    a = np.asarray(x)
    m2 = a.var()
    m4 = ((a - a.mean()) ** 4).mean()
    return math.sqrt(max(m4 - m2 * m2, 0) / (4 * m2 * len(a)))


def assert_mean_sd(d, mean, sd, k=5.0):
    n = len(d)
    m, s = fmean(d), pstdev(d)
    assert abs(m - mean) < k * s / math.sqrt(n) + 1e-9, (m, mean)
    assert abs(s - sd) < k * se_sd(d) + 1e-9, (s, sd)


# ---------------------------------------------------------------------- delay distributions
def test_constant_delay_exact():
    _, v = run("delay 25ms", 10_000)
    d = delays(v)
    assert len(d) == 10_000 and max(abs(x - 0.025) for x in d) < 1e-12


def test_uniform_jitter_mean_spread_and_bounds():
    # netem without a distribution: uniform on [delay - jitter, delay + jitter): sd = jitter / sqrt(3)
    _, v = run("delay 100ms 20ms")
    d = delays(v)
    assert min(d) >= 0.080 and max(d) < 0.120
    assert_mean_sd(d, 0.100, 0.020 / math.sqrt(3))


def test_normal_distribution_mean_spread():
    _, v = run("delay 100ms 20ms distribution normal")
    assert_mean_sd(delays(v), 0.100, 0.020)


def _pareto_t(u):  # iproute2 pareto.c, written out independently of the engine
    return min(((1 - u) ** (-1 / 3) - 1.5) * 4 / 3, 32767 / 8192)


def test_pareto_distribution_mean_spread():
    # Pareto(a=3, xm=1) shifted/scaled as pareto.c, clipped at 32767/8192 sigma: analytic moments of the clip
    c = 1.5 + 0.75 * 32767 / 8192
    ex = 1 + (1 - c**-2) / 2  # E[min(X, c)]
    ex2 = 1 + 2 * (1 - 1 / c)  # E[min(X, c)^2]
    mean_t = (ex - 1.5) * 4 / 3
    sd_t = math.sqrt(ex2 - ex * ex) * 4 / 3
    _, v = run("delay 100ms 10ms distribution pareto", 40_000)
    d = delays(v)
    assert_mean_sd(d, 0.100 + 0.010 * mean_t, 0.010 * sd_t)
    assert min(d) > 0.100 - 0.010 * 0.67  # pareto's left end: (1 - 1.5) * 4/3 sigma


def test_paretonormal_distribution_mean_spread():
    # paretonormal.c: (normal(u) + 3 * pareto(u)) / 4 at the same quantile u; moments by quadrature
    nd = NormalDist()
    us = (np.arange(200_000) + 0.5) / 200_000
    t = np.array([(nd.inv_cdf(u) + 3 * _pareto_t(u)) / 4 for u in us])
    _, v = run("delay 100ms 10ms distribution paretonormal", 30_000)
    assert_mean_sd(delays(v), 0.100 + 0.010 * t.mean(), 0.010 * t.std())


def test_delay_correlation_is_netems_ar1():
    # get_crandom: x_n = (1 - rho) u_n + rho x_{n-1}: lag-1 autocorrelation rho and a shrunken spread
    # (Var = (1-rho)/(1+rho) / 12 for the uniform); that is netem's (known) behaviour, reproduced on purpose
    rho = 0.5
    _, v = run("delay 100ms 20ms 50%")
    d = np.array(delays(v))
    r1 = np.corrcoef(d[:-1], d[1:])[0, 1]
    assert abs(r1 - rho) < 5 / math.sqrt(len(d))
    sd_expected = 0.040 * math.sqrt((1 - rho) / (1 + rho) / 12)
    assert abs(d.std() - sd_expected) < 5 * se_sd(d)
    assert abs(d.mean() - 0.100) < 5 * d.std() / math.sqrt(len(d) * (1 - rho) / (1 + rho))


def test_delay_jitter_reorders_naturally_and_departures_are_by_time():
    _, v = run("delay 50ms 20ms", 10_000, interval=0.001)
    deps = [x.departures[0] for x in v]
    assert sum(1 for a, b in itertools.pairwise(deps) if b < a) > 1000  # later packets overtake: as netem's tfifo


# ---------------------------------------------------------------------- loss models
def test_random_loss_rate():
    eng, v = run("delay 1ms loss 5%")
    lost = sum(1 for x in v if not x.departures)
    se = math.sqrt(0.05 * 0.95 / N)
    assert abs(lost / N - 0.05) < 4 * se
    assert eng.stats.dropped_loss == lost


def bursts(v):
    lengths, cur = [], 0
    for x in v:
        if not x.departures:
            cur += 1
        elif cur:
            lengths.append(cur)
            cur = 0
    if cur:
        lengths.append(cur)
    return lengths


def test_gemodel_simple_gilbert_loss_rate_and_burst_length():
    # p = 1 %, r = 25 %, 1-h = 100 %, 1-k = 0: loss rate p/(p+r) = 3.85 %, mean burst 1/r = 4 packets
    n = 100_000
    _, v = run("delay 1ms loss gemodel 1% 25% 100% 0%", n)
    lost = sum(1 for x in v if not x.departures)
    b = bursts(v)
    # ~960 bursts: relative SE of the loss rate ~ sqrt((1 + CV^2)/960) ~ 4 %, take 4 SE = 16 %
    assert abs(lost / n - 0.01 / 0.26) < 0.16 * 0.01 / 0.26
    # SE of mean burst = sd/sqrt(bursts) = sqrt(0.75)/0.25/31 ~ 0.11; 4 SE
    assert abs(fmean(b) - 4.0) < 4 * math.sqrt(0.75) / 0.25 / math.sqrt(len(b))


def test_gemodel_full_loss_rate():
    # 1-h = 80 % loss in bad, 1-k = 1 % in good: rate = pi_B * 0.8 + pi_G * 0.01 with pi_B = p/(p+r)
    n = 100_000
    p, r = 0.02, 0.2
    _, v = run("delay 1ms loss gemodel 2% 20% 80% 1%", n)
    lost = sum(1 for x in v if not x.departures) / n
    pb = p / (p + r)
    expected = pb * 0.8 + (1 - pb) * 0.01
    assert abs(lost - expected) < 0.12 * expected


def test_gemodel_defaults_are_bernoulli():
    # only p: r = 1-p, 1-h = 1, 1-k = 0 -> Bernoulli(p): loss rate p, mean burst 1/(1-p)
    _, v = run("delay 1ms loss gemodel 10%")
    lost = sum(1 for x in v if not x.departures) / N
    assert abs(lost - 0.10) < 4 * math.sqrt(0.09 / N)
    assert abs(fmean(bursts(v)) - 1 / 0.9) < 0.05


def _four_state_loss_rate(p13, p31, p32, p23, p14):
    # the 4-state Markov chain as man tc-netem describes it (1 gap rx, 2 burst rx, 3 burst loss, 4 isolated loss)
    P = np.zeros((4, 4))
    P[0, 2], P[0, 3], P[0, 0] = p13, p14, 1 - p13 - p14
    P[1, 2], P[1, 1] = p23, 1 - p23
    P[2, 0], P[2, 1], P[2, 2] = p31, p32, 1 - p31 - p32
    P[3, 0] = 1.0
    w, vecs = np.linalg.eig(P.T)
    pi = np.real(vecs[:, np.argmin(abs(w - 1))])
    pi /= pi.sum()
    return pi[2] + pi[3]


def test_state_model_loss_rate():
    n = 100_000
    params = (0.02, 0.30, 0.50, 0.20, 0.01)
    _, v = run("delay 1ms loss state 2% 30% 50% 20% 1%", n)
    lost = sum(1 for x in v if not x.departures) / n
    expected = _four_state_loss_rate(*params)
    assert abs(lost - expected) < 0.12 * expected


def test_state_model_defaults_are_bernoulli():
    _, v = run("delay 1ms loss state 5%")
    lost = sum(1 for x in v if not x.departures) / N
    assert abs(lost - 0.05) < 4 * math.sqrt(0.05 * 0.95 / N)
    assert abs(fmean(bursts(v)) - 1 / 0.95) < 0.05


def test_corrupt_is_a_drop_for_udp():
    eng, v = run("delay 1ms corrupt 5%")
    dropped = sum(1 for x in v if not x.departures)
    assert abs(dropped / N - 0.05) < 4 * math.sqrt(0.05 * 0.95 / N)
    assert eng.stats.dropped_corrupt == dropped and eng.stats.dropped_loss == 0


# ---------------------------------------------------------------------- duplicate, reorder
def test_duplicate_rate():
    eng, v = run("delay 10ms duplicate 10%")
    dup = sum(1 for x in v if len(x.departures) == 2)
    assert abs(dup / N - 0.10) < 4 * math.sqrt(0.09 / N)
    assert eng.stats.duplicated == dup


def test_duplicate_copy_is_subject_to_loss():
    # netem re-enqueues the clone at the root: it meets the loss draw again. P(2 copies) = d (1-l)^2 ...
    # (original's loss draw cancels one of two copies): copies = 1 + dup - loss(orig) - loss(clone | dup)
    _, v = run("delay 1ms duplicate 50% loss 20%", 40_000)
    mean_copies = fmean(len(x.departures) for x in v)
    expected = 0.5 * (2 - 0.2 - 0.8 * 0.2) + 0.5 * 0.8  # dup: 2 - l - (1-l) l ; no dup: 1 - l
    assert abs(mean_copies - expected) < 0.02


def test_reorder_rate_with_gap():
    # counter logic: after a reordered packet gap-1 packets go normally, then each is reordered w.p. P:
    # fraction = 1 / ((gap - 1) + 1/P) = 1/(4 + 4) for gap 5, P = 25 %
    eng, v = run("delay 10ms reorder 25% gap 5")
    frac = sum(1 for x in v if x.reordered) / N
    assert abs(frac - 0.125) < 0.01
    reordered_times = [x.departures[0] - k * 0.001 for k, x in enumerate(v) if x.reordered]
    assert max(reordered_times) == 0.0  # sent at once, ahead of the delayed ones
    assert eng.stats.reordered == round(frac * N)


def test_reorder_default_gap_and_overtaking():
    _, v = run("delay 10ms reorder 10%")
    frac = sum(1 for x in v if x.reordered) / N
    assert abs(frac - 0.10) < 4 * math.sqrt(0.09 / N)
    deps = [x.departures[0] for x in v]
    order = sorted(range(N), key=lambda k: deps[k])
    out_of_order = sum(1 for a, b in itertools.pairwise(order) if b < a)
    assert out_of_order > 0.5 * frac * N  # each reordered packet overtakes those still delayed


# ---------------------------------------------------------------------- rate, queueing, limit
def test_rate_spacing_and_queueing_delay():
    # 1000 B every 4 ms into 1 Mbit/s (8 ms per packet): departures exactly 8 ms apart, packet k waits
    # (k+1)*8 - 4k ms: departure = max(arrival + delay, last) + size/rate
    _eng, v = run("rate 1mbit limit 100000", 10_000, interval=0.004, size=1000)
    deps = np.array([x.departures[0] for x in v])
    assert np.allclose(np.diff(deps), 0.008)
    k = np.arange(10_000)
    assert np.allclose(deps - k * 0.004, (k + 1) * 0.008 - k * 0.004)


def test_rate_with_overhead_and_cells():
    _, v = run("rate 1mbit 20 limit 100000", 10_000, interval=0.004, size=1000)
    assert np.allclose(np.diff([x.departures[0] for x in v]), (1000 + 20) * 8 / 1e6)
    # ATM-like cells: 100 B -> ceil(100/48) = 3 cells of 48 + 5 bytes = 159 B on the wire
    _, v = run("rate 1mbit 0 48 5 limit 100000", 10_000, interval=0.0001, size=100)
    assert np.allclose(np.diff([x.departures[0] for x in v]), 159 * 8 / 1e6)


def test_rate_under_capacity_adds_only_transmission_time():
    _, v = run("delay 50ms rate 1mbit", 10_000, interval=0.010, size=1000)
    assert np.allclose([x.departures[0] - k * 0.010 for k, x in enumerate(v)], 0.058)


def test_limit_drops_with_rate():
    # offered 2x the rate: the queue stays at `limit`, about half of what arrives is dropped
    eng, v = run("rate 1mbit limit 50", 20_000, interval=0.004, size=1000)
    dropped = sum(1 for x in v if x.reason == "limit")
    assert eng.stats.max_held <= 50
    assert abs(dropped / 20_000 - 0.5) < 0.01
    held_delay = max(x.departures[0] - k * 0.004 for k, x in enumerate(v) if x.departures)
    assert held_delay <= 50 * 0.008 + 1e-9  # at most `limit` packets ahead


def test_limit_counts_packets_in_delay_too():
    # no rate: 1 packet/ms held 100 ms with limit 50: 50 held at once, so half of the arrivals are dropped
    eng, v = run("delay 100ms limit 50", 20_000)
    dropped = sum(1 for x in v if x.reason == "limit") / 20_000
    assert eng.stats.max_held == 50 and abs(dropped - 0.5) < 0.01


# ---------------------------------------------------------------------- bulk traffic and phases
def test_bulk_traffic_congests_the_uplink_like_the_paper():
    # paper-latency's phase: rate 2mbit limit 150 with 2.4 Mbit/s of modelled bulk; control: 100 B every 20 ms
    spec = parse_netem("delay 4ms 1ms rate 2mbit limit 150")
    eng = ImpairmentEngine(parse_netem("delay 4ms 1ms"), seed=3)
    eng.set_spec(spec, 0.0)
    eng.set_bulk(2400, 0.0)
    out = []
    for k in range(1500):  # 30 s; bulk stops at 20 s
        t = k * 0.02
        if abs(t - 20.0) < 1e-9:
            eng.set_bulk(0, t)
            eng.set_spec(parse_netem("delay 4ms 1ms"), t)
        out.append((t, eng.submit(t, 100)))
    d = {round(t, 2): (v.departures[0] - t if v.departures else None) for t, v in out}
    # queue grows at 0.4 Mbit/s: after 1 s about 0.4 Mbit / 2 Mbit/s = 200 ms of queueing
    near1 = [x for t, x in d.items() if 0.9 <= t <= 1.1 and x is not None]
    assert 0.15 < fmean(near1) < 0.25
    # full queue: 150 x 1400 B at 2 Mbit/s = 840 ms
    late = [x for t, x in d.items() if 10 <= t < 20 and x is not None]
    assert 0.70 < fmean(late) < 0.86
    lost = sum(1 for t, x in d.items() if 10 <= t < 20 and x is None) / 500
    assert 0.05 < lost < 0.9 and eng.stats.bulk_dropped_limit > 0 and eng.stats.dropped_limit > 0
    assert eng.stats.max_held <= 150
    # cleared: the queue drains within ~1 s after the bulk stops
    after = [x for t, x in d.items() if t >= 22 and x is not None]
    assert max(after) < 0.006


def test_seeded_and_reproducible():
    a = [x.departures for x in run("delay 20ms 10ms distribution normal loss 5% duplicate 5%", 10_000, seed=9)[1]]
    b = [x.departures for x in run("delay 20ms 10ms distribution normal loss 5% duplicate 5%", 10_000, seed=9)[1]]
    c = [x.departures for x in run("delay 20ms 10ms distribution normal loss 5% duplicate 5%", 10_000, seed=10)[1]]
    assert a == b and a != c


@pytest.mark.parametrize("text", ["loss 100%", "delay 4ms loss 100%"])
def test_total_loss(text):
    _, v = run(text, 10_000)
    assert all(not x.departures for x in v)
