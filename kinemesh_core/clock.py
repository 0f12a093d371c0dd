"""Clock models: map a sensor's free-running clock to the master clock (``docs/recording_format.md``).

The master synchronises each sensor daemon with PTP-like exchanges: the master sends SYNC at ``t1`` (master
clock), the daemon receives it at ``t2`` (its clock), answers with DELAY_REQ at ``t3`` (its clock), and the
master receives that at ``t4`` (master clock). From one exchange

    offset = ((t2 - t1) - (t4 - t3)) / 2        (sensor clock minus master clock)
    delay  = ((t2 - t1) + (t4 - t3)) / 2        (one-way network delay)

under the assumption that the path is symmetric. Network jitter is one-sided (queues only add delay) and
usually asymmetric, so an exchange with a large delay also has a biased offset; the fit keeps the
lowest-delay exchanges of each time window and fits offset and drift through them by robust least squares.

Sign convention, written once: ``t_sensor = t_master + offset(t_sensor)`` with
``offset(t_sensor) = offset_ns + drift * (t_sensor - t_ref_sensor_ns)``. ``drift`` is dimensionless
(``50e-6`` = the sensor clock runs 50 ppm fast relative to the master).

Units: every time, offset, delay and jitter is an int64 number of nanoseconds (``*_ns``), on every API boundary
and in every file; drift is dimensionless (:attr:`ClockModel.drift_ppm` gives ppm); spans and window lengths of
the fit's options are float seconds (``*_s``). Conversion to ms or µs happens only where a value is shown.

Precision: epoch timestamps are ~1.8e18 ns, beyond float64's 2**53 exact integers. Every computation subtracts
an int64 reference first and only then converts the (small) difference to float.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any, overload

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinemesh_core.typed import IntArray


@dataclass(frozen=True)
class ClockExchange:
    """One PTP-like exchange: ``t1``/``t4`` on the master clock, ``t2``/``t3`` on the sensor clock (int64 ns)."""

    t1_master_ns: int
    t2_sensor_ns: int
    t3_sensor_ns: int
    t4_master_ns: int

    def __post_init__(self) -> None:
        for name in ("t1_master_ns", "t2_sensor_ns", "t3_sensor_ns", "t4_master_ns"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer):
                raise ValueError(f"ClockExchange.{name} must be an integer number of ns, got {v!r}")
            object.__setattr__(self, name, int(v))
        if self.t4_master_ns < self.t1_master_ns:
            raise ValueError(
                f"ClockExchange: t4_master_ns ({self.t4_master_ns}) is before t1_master_ns ({self.t1_master_ns})"
            )
        if self.t3_sensor_ns < self.t2_sensor_ns:
            raise ValueError(
                f"ClockExchange: t3_sensor_ns ({self.t3_sensor_ns}) is before t2_sensor_ns ({self.t2_sensor_ns})"
            )

    def to_dict(self) -> dict[str, int]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ClockExchange:
        try:
            return cls(int(d["t1_master_ns"]), int(d["t2_sensor_ns"]), int(d["t3_sensor_ns"]), int(d["t4_master_ns"]))
        except KeyError as exc:
            raise ValueError(f"clock exchange is missing the field {exc.args[0]!r}") from None


def offset_and_delay(ex: ClockExchange) -> tuple[int, int]:
    """Offset (sensor minus master) and one-way delay of one exchange, int ns (halves rounded down)."""
    forward = ex.t2_sensor_ns - ex.t1_master_ns  # python ints: exact
    backward = ex.t4_master_ns - ex.t3_sensor_ns
    return (forward - backward) // 2, (forward + backward) // 2


def exchanges_to_array(exchanges: Sequence[ClockExchange] | ArrayLike) -> IntArray:
    """Exchanges as an (n, 4) int64 array of (t1, t2, t3, t4); accepts such an array too."""
    if isinstance(exchanges, np.ndarray):
        arr = exchanges
    else:
        seq: list[Any] = list(exchanges)  # type: ignore[arg-type]
        if seq and isinstance(seq[0], ClockExchange):
            arr = np.array([[e.t1_master_ns, e.t2_sensor_ns, e.t3_sensor_ns, e.t4_master_ns] for e in seq], np.int64)
        else:
            arr = np.asarray(seq)
    if arr.size == 0:
        return np.zeros((0, 4), np.int64)
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise ValueError(f"clock exchanges must be (n, 4) (t1, t2, t3, t4), got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"clock exchanges must be integer ns, got dtype {arr.dtype}")
    return arr.astype(np.int64, copy=False)


@dataclass(frozen=True)
class ClockFitOptions:
    """How :func:`fit_clock_model` filters and fits exchanges.

    window_s : exchanges are grouped in windows of this length (sensor time); in each window only the
        ``keep_fraction`` with the lowest delay are kept (at least one per window).
    keep_fraction : fraction kept per window.
    huber_k : Huber threshold in robust standard deviations for the IRLS line fit.
    min_span_s : below this time span of kept exchanges, drift is not observable: it is fixed to 0.
    """

    window_s: float = 2.0
    keep_fraction: float = 0.25
    huber_k: float = 1.5
    min_span_s: float = 1.0

    def __post_init__(self) -> None:
        if not self.window_s > 0:
            raise ValueError(f"ClockFitOptions.window_s must be > 0, got {self.window_s}")
        if not 0 < self.keep_fraction <= 1:
            raise ValueError(f"ClockFitOptions.keep_fraction must be in (0, 1], got {self.keep_fraction}")
        if not self.huber_k > 0:
            raise ValueError(f"ClockFitOptions.huber_k must be > 0, got {self.huber_k}")
        if not self.min_span_s >= 0:
            raise ValueError(f"ClockFitOptions.min_span_s must be >= 0, got {self.min_span_s}")


@dataclass(frozen=True)
class ClockModel:
    """Affine map between a sensor clock and the master clock.

    ``t_sensor = t_master + offset_ns + drift * (t_sensor - t_ref_sensor_ns)``.

    Attributes
    ----------
    offset_ns : sensor minus master clock at ``t_ref_sensor_ns`` (int ns; may be ~1e9 or more).
    drift : d(offset)/d(t_sensor), dimensionless (1e-6 = 1 ppm).
    t_ref_sensor_ns : reference time on the sensor clock (int ns).
    n_used, n_total : exchanges used by the fit / given to it.
    residual_rms_ns : RMS of the used exchanges' offsets about the fitted line (int ns).
    jitter_ns : robust std (1.4826 * MAD) of *all* exchanges' offsets about the line: the noise of one exchange
        (int ns).
    delay_min_ns, delay_median_ns : one-way delay over all exchanges (int ns).
    span_s : sensor-time span of the used exchanges (a duration, float seconds).
    drift_fitted : False when the span was too short and drift was fixed to 0.

    Every ``*_ns`` field holds an ``int``: a float given to the constructor (a literal such as ``2.5e9``, or a
    model file written when these fields were float ns) is rounded to the nanosecond.
    """

    offset_ns: int
    drift: float
    t_ref_sensor_ns: int
    n_used: int = 0
    n_total: int = 0
    residual_rms_ns: int = 0
    jitter_ns: int = 0
    delay_min_ns: int = 0
    delay_median_ns: int = 0
    span_s: float = 0.0
    drift_fitted: bool = True

    def __post_init__(self) -> None:
        for name in _NS_FIELDS:
            object.__setattr__(self, name, _as_ns(getattr(self, name), f"ClockModel.{name}"))
        if not (np.isfinite(self.drift) and abs(self.drift) < 0.01):
            raise ValueError(f"ClockModel.drift must be finite and below 1 % (10000 ppm), got {self.drift}")

    @classmethod
    def identity(cls, t_ref_sensor_ns: int = 0) -> ClockModel:
        """The sensor clock *is* the master clock (e.g. playback already in master time)."""
        return cls(0, 0.0, t_ref_sensor_ns, drift_fitted=False)

    @property
    def drift_ppm(self) -> float:
        return self.drift * 1e6

    def offset_at(self, t_sensor_ns: int) -> int:
        """Sensor minus master clock (int ns, rounded) at a sensor time."""
        return self.offset_ns + round(self.drift * float(int(t_sensor_ns) - self.t_ref_sensor_ns))

    @overload
    def to_master(self, t_sensor_ns: int) -> int: ...
    @overload
    def to_master(self, t_sensor_ns: ArrayLike) -> IntArray: ...
    def to_master(self, t_sensor_ns: int | ArrayLike) -> int | IntArray:
        """Master time (int64 ns, rounded) of sensor time(s); an int gives an int, an array an int64 array."""
        if isinstance(t_sensor_ns, int | np.integer):
            # The (possibly epoch-sized) offset stays an exact integer; only drift * u is a float.
            u = int(t_sensor_ns) - self.t_ref_sensor_ns
            return self.t_ref_sensor_ns + u - self.offset_ns + round(-(self.drift * u))
        t = _as_int64(t_sensor_ns, "t_sensor_ns")
        ua = t - np.int64(self.t_ref_sensor_ns)
        corr = np.rint(-(self.drift * ua.astype(np.float64))).astype(np.int64)
        return t - np.int64(self.offset_ns) + corr

    @overload
    def to_sensor(self, t_master_ns: int) -> int: ...
    @overload
    def to_sensor(self, t_master_ns: ArrayLike) -> IntArray: ...
    def to_sensor(self, t_master_ns: int | ArrayLike) -> int | IntArray:
        """Sensor time (int64 ns, rounded) of master time(s); the exact inverse of :meth:`to_master` up to 1 ns."""
        # t_m = t_ref - offset + u (1 - drift)  =>  u = (t_m - t_ref + offset) / (1 - drift)
        # v = t_m - t_ref + offset is exact in integers; only the small correction u - v is a float.
        if isinstance(t_master_ns, int | np.integer):
            v = int(t_master_ns) - self.t_ref_sensor_ns + self.offset_ns  # ~ u, exact int
            u_corr = float(v) * self.drift / (1.0 - self.drift)  # u - v, small
            return self.t_ref_sensor_ns + v + round(u_corr)
        t = _as_int64(t_master_ns, "t_master_ns")
        va = t - np.int64(self.t_ref_sensor_ns) + np.int64(self.offset_ns)
        vf = va.astype(np.float64)
        u_corr_a = vf * self.drift / (1.0 - self.drift)
        return np.int64(self.t_ref_sensor_ns) + va + np.rint(u_corr_a).astype(np.int64)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ClockModel:
        """Inverse of :meth:`to_dict`. Older files hold the ``*_ns`` fields as float ns: they load, rounded."""
        known = set(cls.__dataclass_fields__)
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"clock model has unknown fields {sorted(unknown)}; known: {sorted(known)}")
        for req in ("offset_ns", "drift", "t_ref_sensor_ns"):
            if req not in d:
                raise ValueError(f"clock model is missing the field {req!r}")
        return cls(**d)


def declared_clock_model(offset_ns: int, drift_ppm: float) -> ClockModel:
    """The clock model of a clock declared as ``t_sensor_ns = (1 + drift_ppm·1e-6)·t_master_ns + offset_ns``.

    That is the convention of rig descriptions (``rig.yaml`` of ``kinemesh import``): the sensor clock reads
    ``offset_ns`` at master time 0 and runs ``drift_ppm`` fast. In :class:`ClockModel`'s convention
    (``t_sensor = t_master + offset + drift·(t_sensor − t_ref)``) it is exactly ``t_ref_sensor_ns = offset_ns``
    (the sensor time at master 0), ``offset_ns = offset_ns`` and ``drift = d / (1 + d)`` with ``d = drift_ppm·1e-6``,
    since ``dt_sensor/dt_master = 1 / (1 − drift) = 1 + d``. Both offsets stay integers: the map is exact to the
    nanosecond even for epoch-sized offsets.
    """
    off = _as_ns(offset_ns, "offset_ns")
    d = float(drift_ppm) * 1e-6
    if not (np.isfinite(d) and abs(d) < 0.01):
        raise ValueError(f"drift_ppm must be finite and below 10000 ppm, got {drift_ppm!r}")
    return ClockModel(offset_ns=off, drift=d / (1.0 + d), t_ref_sensor_ns=off, drift_fitted=False)


_NS_FIELDS = ("offset_ns", "t_ref_sensor_ns", "residual_rms_ns", "jitter_ns", "delay_min_ns", "delay_median_ns")


def _as_ns(v: object, name: str) -> int:
    """``v`` as an int number of ns: ints pass, finite reals are rounded, anything else is refused."""
    if isinstance(v, bool):
        raise ValueError(f"{name} must be a number of ns, got {v!r}")
    if isinstance(v, int | np.integer):
        return int(v)
    if isinstance(v, float | np.floating) and np.isfinite(v):
        return round(float(v))
    raise ValueError(f"{name} must be a finite number of ns, got {v!r}")


def _as_int64(t: ArrayLike, name: str) -> IntArray:
    a = np.asarray(t)
    if not np.issubdtype(a.dtype, np.integer):
        raise ValueError(
            f"{name} must be integer ns (int64), got dtype {a.dtype}; float64 cannot hold epoch ns exactly"
        )
    return a.astype(np.int64, copy=False)


def _robust_std(r: NDArray[np.float64]) -> float:
    med = float(np.median(r))
    return 1.4826 * float(np.median(np.abs(r - med)))


def _huber_line(x: NDArray[np.float64], y: NDArray[np.float64], fit_slope: bool, k: float) -> tuple[float, float]:
    """Robust (IRLS, Huber) line ``y = a + b x``; ``b = 0`` when ``fit_slope`` is False."""
    w = np.ones_like(x)
    a, b = float(np.median(y)), 0.0
    for _ in range(30):
        if fit_slope:
            A = np.stack([np.ones_like(x), x], axis=1)
            sw = np.sqrt(w)
            sol, *_ = np.linalg.lstsq(A * sw[:, None], y * sw, rcond=None)
            a_new, b_new = float(sol[0]), float(sol[1])
        else:
            a_new, b_new = float(np.sum(w * y) / np.sum(w)), 0.0
        r = y - (a_new + b_new * x)
        c = k * max(_robust_std(r), 1.0)  # 1 ns floor: exact synthetic data would give 0
        w = np.where(np.abs(r) <= c, 1.0, c / np.maximum(np.abs(r), 1e-12))
        done = abs(a_new - a) < 1e-3 and abs(b_new - b) < 1e-15
        a, b = a_new, b_new
        if done:
            break
    return a, b


def _lower_support_line(x: NDArray[np.float64], y: NDArray[np.float64], x_at: float) -> tuple[float, float]:
    """Line below every point (x, y) that is highest at ``x_at``: (value at x_at, slope).

    This is the linear programme of Moon, Skelly & Towsley (1999) for clock skew from one-way delays: the
    optimum is the lower convex hull's edge above ``x_at``. One-sided (queueing) jitter only ever adds delay,
    so the floor of the delays is the noise-free line; its bias shrinks like (mean jitter) / (number of points).
    """
    order = np.lexsort((y, x))
    xs, ys = x[order], y[order]
    keep = np.ones(xs.size, bool)
    keep[1:] = xs[1:] != xs[:-1]  # equal x: keep the lowest y (sorted first)
    xs, ys = xs[keep], ys[keep]
    if xs.size == 1:
        return float(ys[0]), 0.0
    hull: list[int] = []
    for i in range(xs.size):
        while len(hull) >= 2:
            i0, i1 = hull[-2], hull[-1]
            cross = (xs[i1] - xs[i0]) * (ys[i] - ys[i0]) - (ys[i1] - ys[i0]) * (xs[i] - xs[i0])
            if cross <= 0:
                hull.pop()
            else:
                break
        hull.append(i)
    hx, hy = xs[hull], ys[hull]
    j = int(np.clip(np.searchsorted(hx, x_at, side="right") - 1, 0, hx.size - 2))
    slope = float((hy[j + 1] - hy[j]) / (hx[j + 1] - hx[j]))
    return float(hy[j] + slope * (x_at - hx[j])), slope


def fit_clock_model(
    exchanges: Sequence[ClockExchange] | ArrayLike,
    options: ClockFitOptions | None = None,
) -> ClockModel:
    """Fit offset and drift to PTP-like exchanges, robust to one-sided, asymmetric network jitter.

    Method
    ------
    1. Keep the exchanges with a sane round trip (``t4 - t1 >= t3 - t2``).
    2. Robust first line: in each ``window_s`` window keep the ``keep_fraction`` lowest-delay exchanges and fit
       offset = a + b t through them by IRLS (Huber).
    3. Consistency: an exchange with delay d cannot be off the true offset by more than ``d - d_min`` (the jitter
       of each leg is >= 0); exchanges that break this bound by more than a few robust sigmas (clock steps,
       mis-stamped packets) are dropped.
    4. Final line: fit the **floor** of each direction separately (forward ``t2 - t1 = offset + d0 + e_f``,
       backward ``t4 - t3 = -offset + d0 + e_b``, with e >= 0) by the lower-support-line LP, and combine
       ``offset = (F - B) / 2``, ``drift = (F' - B') / 2``. Each floor is biased by only ~(mean jitter / n), so an
       asymmetric jitter (one leg much noisier) no longer biases the offset by half its mean.

    A constant asymmetry of the base delays is invisible to any two-way method (it biases the offset by half of it).

    Parameters
    ----------
    exchanges : sequence of :class:`ClockExchange`, or an (n, 4) int64 array of (t1, t2, t3, t4).
    options : filtering and fitting options (:class:`ClockFitOptions`).

    Returns
    -------
    ClockModel with ``t_ref_sensor_ns`` at the mean sensor time of the used exchanges (where the offset is
    best determined); ``n_used`` counts the exchanges kept after step 3.

    Raises
    ------
    ValueError
        With fewer than 2 usable exchanges, or a malformed array.
    """
    opts = options or ClockFitOptions()
    ex = exchanges_to_array(exchanges)
    n_total = int(ex.shape[0])
    t1, t2, t3, t4 = ex[:, 0], ex[:, 1], ex[:, 2], ex[:, 3]
    # Exact integer arithmetic for the differences (each well within int64), floats only after removing a reference.
    fwd = t2 - t1
    bwd = t4 - t3
    round_trip_ok = ((t4 - t1) >= (t3 - t2)) & (t3 >= t2) & (t4 >= t1)
    usable = np.flatnonzero(round_trip_ok)
    if usable.size < 2:
        raise ValueError(
            f"fit_clock_model needs at least 2 usable clock exchanges, got {usable.size} of {n_total} "
            "(an exchange is unusable when its sensor turnaround t3-t2 exceeds the master round trip t4-t1); "
            "record clock-sync exchanges during the capture"
        )
    fwd, bwd = fwd[usable], bwd[usable]
    f_ref, b_ref = int(np.median(fwd)), int(np.median(bwd))
    fwd_r = (fwd - np.int64(f_ref)).astype(np.float64)
    bwd_r = (bwd - np.int64(b_ref)).astype(np.float64)
    off_ref = (f_ref - b_ref) / 2.0  # offset = off_ref + (fwd_r - bwd_r) / 2
    offset_r = (fwd_r - bwd_r) / 2.0
    delay = (fwd_r + bwd_r) / 2.0 + (f_ref + b_ref) / 2.0
    t_mid = t2[usable] + (t3[usable] - t2[usable]) // 2  # sensor time of the measurement
    t0 = int(np.min(t_mid))
    x = (t_mid - np.int64(t0)).astype(np.float64)  # ns since the first usable exchange

    # 2. robust first line through the lowest-delay exchanges of each window
    win = np.floor(x / (opts.window_s * 1e9)).astype(np.int64)
    keep: list[int] = []
    for w in np.unique(win):
        idx = np.flatnonzero(win == w)
        k = max(1, round(opts.keep_fraction * idx.size))
        keep.extend(idx[np.argsort(delay[idx], kind="stable")[:k]].tolist())
    kept = np.array(sorted(keep), dtype=np.int64)
    if kept.size < 2:
        kept = np.argsort(delay, kind="stable")[:2]
    span_s = float((x.max() - x.min()) / 1e9)
    fit_drift = span_s >= opts.min_span_s and float((x[kept].max() - x[kept].min()) / 1e9) > 0
    xc = float(np.mean(x[kept]))
    a0, b0 = _huber_line(x[kept] - xc, offset_r[kept], fit_drift, opts.huber_k)

    # 3. delay-bound consistency
    r0 = offset_r - (a0 + b0 * (x - xc))
    s0 = max(_robust_std(r0[kept]), 1.0)
    tol = 4.0 * s0 + 10_000.0  # ns
    inl = np.flatnonzero(np.abs(r0) <= (delay - delay.min()) + tol)
    if inl.size < 2:
        inl = kept

    # 4. floors of the two directions
    xm = float(np.mean(x[inl]))
    if fit_drift:
        vf, sf = _lower_support_line(x[inl], fwd_r[inl], xm)
        vb, sb = _lower_support_line(x[inl], bwd_r[inl], xm)
        a, b = (vf - vb) / 2.0, (sf - sb) / 2.0
    else:
        a, b = (float(fwd_r[inl].min()) - float(bwd_r[inl].min())) / 2.0, 0.0
    if not (np.isfinite(a) and np.isfinite(b) and abs(b) < 0.01):
        a, b, xm = a0, b0, xc  # degenerate floors (e.g. all points on one x): keep the robust line

    t_ref = t0 + round(xm)
    line = a + b * (x - xm)
    return ClockModel(
        offset_ns=round(off_ref + a + b * (t_ref - t0 - xm)),
        drift=b,
        t_ref_sensor_ns=t_ref,
        n_used=int(inl.size),
        n_total=n_total,
        residual_rms_ns=round(float(np.sqrt(np.mean((offset_r[kept] - line[kept]) ** 2)))),
        jitter_ns=round(_robust_std(offset_r - line)),
        delay_min_ns=round(float(np.min(delay))),
        delay_median_ns=round(float(np.median(delay))),
        span_s=span_s,
        drift_fitted=fit_drift,
    )
