"""``uavedge netem``: list, show, relay (userspace backend), apply (tc backend: netem, or tbf where the kernel has no
netem), queuecheck (the kernel queue against the relay), import-trace (uccmisl, mahimahi)."""

from __future__ import annotations

import asyncio
import contextlib
import json
import signal
import sys
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import typer

from netem_profiles.constants import DIRECTIONS
from netem_profiles.profile import Profile, ProfileError, list_profiles, load_profile
from netem_profiles.sources import MAX_SOURCES, SOURCE_IDLE_S
from netem_profiles.tbf import ETH_HEADER_BYTES
from uavedge import flags
from uavedge.netaddr import hostport_flag

app = typer.Typer(
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    help="Network impairment profiles (TOML, in netem's own syntax) and their two backends: the userspace UDP "
    "relay for loopback runs and tc netem for docker compose.",
)

PROFILE_HELP = "A shipped profile name (see `uavedge netem list`) or a path to a profile .toml file."


def _profile(value: str) -> Profile:
    try:
        return load_profile(value)
    except ProfileError as exc:  # printed unwrapped: the message names file, phase and field
        typer.echo(f"error: bad profile: {exc}", err=True)
        raise typer.Exit(2) from None


@app.command("list")
def list_command() -> None:
    """List the shipped profiles with their descriptions."""
    rows = list_profiles()
    width = max((len(n) for n, _ in rows), default=0)
    for name, desc in rows:
        typer.echo(f"{name:<{width}}  {desc}")


@app.command("show")
def show_command(
    profile: str = typer.Argument(..., help=PROFILE_HELP),
    as_json: bool = typer.Option(False, "--json", help="Print the timeline as JSON instead of text."),
) -> None:
    """Print the resolved timeline of PROFILE: each segment with both links' netem parameters, SINR and bulk."""
    from netem_profiles.spec import render_args

    prof = _profile(profile)
    segs = prof.timeline()
    mm = prof.mahimahi

    def link_text(st: Any, direction: str) -> str:
        if mm is not None and mm.trace(direction) is not None:
            return mm.describe(direction)
        return " ".join(render_args(getattr(st, direction)))

    if as_json:
        out: dict[str, Any] = {
            "name": prof.name,
            "description": prof.description,
            "duration_s": prof.duration_s,
            "source": prof.source,
            "segments": [
                {
                    "start_s": s.start_s,
                    "end_s": s.end_s,
                    "label": s.state.label,
                    "sinr_db": s.state.sinr_db,
                    "uplink_bulk_kbit": s.state.uplink_bulk_kbit,
                    "uplink": link_text(s.state, "uplink"),
                    "downlink": link_text(s.state, "downlink"),
                }
                for s in segs
            ],
        }
        typer.echo(json.dumps(out, indent=2))
        return
    typer.echo(f"{prof.name}: {prof.description}")
    typer.echo(f"duration {prof.duration_s:g} s, source {prof.source}" + (" (radio model on)" if prof.radio else ""))
    for s in segs:
        st = s.state
        sinr = "-" if st.sinr_db is None else f"{st.sinr_db:g} dB"
        typer.echo(f"[{s.start_s:7.2f}, {s.end_s:7.2f}) {st.label}: sinr {sinr}, bulk {st.uplink_bulk_kbit:g} kbit/s")
        typer.echo(f"    uplink:   {link_text(st, 'uplink')}")
        typer.echo(f"    downlink: {link_text(st, 'downlink')}")


def _run_with_signals(coro_factory: Callable[[asyncio.Event], Awaitable[Any]]) -> Any:
    async def main() -> Any:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(sig, stop.set)
        return await coro_factory(stop)

    return asyncio.run(main())


@app.command("relay")
def relay_command(
    profile: str = typer.Option(..., "--profile", help=PROFILE_HELP),
    listen: str = typer.Option(..., "--listen", help="HOST:PORT the UAV agents send to (the relay's UAV side)."),
    edge: str = typer.Option(
        ...,
        "--edge",
        help="HOST:PORT of the edge service; each UAV source gets its own "
        "upstream socket, and the edge's replies to it go back to that UAV.",
    ),
    kpi_to: str | None = typer.Option(
        None,
        "--kpi-to",
        help="HOST:PORT to publish the profile's SINR to, every "
        "0.25 s, in the modem KPI feed format (the agent's "
        "KPI port). Default: no feed.",
    ),
    seed: int | None = typer.Option(
        None, "--seed", help="Seed of the impairment engines (reproducible runs). Default: random, printed at start."
    ),
    start_at: float | None = typer.Option(
        None,
        "--start-at",
        help="Unix time of the profile's origin (phase "
        "start_s is relative to it); before it the "
        "profile's default state applies. Default: launch.",
    ),
    source_idle: float = typer.Option(
        SOURCE_IDLE_S,
        "--source-idle",
        help="Seconds without a datagram (either way) after which a UAV source address is forgotten and its "
        f"upstream socket closed (a rebound UAV's old port); at most {MAX_SOURCES} sources are held.",
    ),
    report_every: float | None = typer.Option(
        None, "--report-every", help='Print the source table\'s size as a {"event": "sources"} line every S seconds.'
    ),
) -> None:
    """Userspace UDP relay applying PROFILE: UAV-to-edge datagrams get the uplink impairments, edge-to-UAV the
    downlink ones (netem semantics). Payload-agnostic. Stops cleanly on SIGTERM/SIGINT and prints a JSON
    stats line to stderr."""
    from netem_profiles.relay import run_relay

    prof = _profile(profile)
    listen_a = hostport_flag(listen, "--listen")
    edge_a = hostport_flag(edge, "--edge")
    kpi_a = hostport_flag(kpi_to, "--kpi-to")
    assert listen_a is not None and edge_a is not None  # required options
    flags.in_range(source_idle, "--source-idle", 0.1, 86400.0, "s")
    if report_every is not None:
        flags.in_range(report_every, "--report-every", 0.1, 3600.0, "s")
    try:
        _run_with_signals(
            lambda stop: run_relay(
                prof,
                listen_a,
                edge_a,
                kpi_to=kpi_a,
                seed=seed,
                start_at=start_at,
                stop_event=stop,
                source_idle_s=source_idle,
                report_every=report_every,
            )
        )
    except OSError as exc:
        typer.echo(f"relay: cannot bind --listen {listen}: {exc}", err=True)
        raise typer.Exit(2) from None


@app.command("apply")
def apply_command(
    profile: str = typer.Option(..., "--profile", help=PROFILE_HELP),
    dev: str = typer.Option(..., "--dev", help="Network interface to put the netem qdisc on (e.g. eth0)."),
    link: str = typer.Option(
        ...,
        "--link",
        help="Which side of the profile this interface carries: uplink "
        "(UAV-to-edge egress) or downlink (edge-to-UAV egress).",
    ),
    dry_run: bool = typer.Option(False, "--dry-run", help="Print the tc commands with their times; run nothing."),
    kpi_to: str | None = typer.Option(
        None,
        "--kpi-to",
        help="HOST:PORT to publish the SINR feed to (sidecar in the UAV's network namespace). Default: none.",
    ),
    bulk_to: str | None = typer.Option(
        None,
        "--bulk-to",
        help="HOST:PORT discard target for the UAV's bulk "
        "uplink traffic (really sent at uplink_bulk_kbit; "
        "uplink only). Default: no bulk.",
    ),
    start_at: float | None = typer.Option(None, "--start-at", help="Unix time of the profile origin. Default: now."),
    tc: str = typer.Option("tc", "--tc", help="The tc binary."),
    backend: str = typer.Option(
        "netem",
        "--backend",
        help="netem: every parameter of each phase (needs sch_netem). tbf: only the rate and queue parts (rate, "
        "limit in packets, packet overhead) as a token bucket with a packet FIFO, for kernels without netem; each "
        "step says what it applied and what it could not (delay, loss, ... need netem or the relay). auto: netem if "
        "the kernel accepts a netem qdisc on DEV, else tbf (the choice is printed).",
    ),
    netns: str | None = typer.Option(
        None, "--netns", help="Run tc (`tc -n NETNS`) and make the bulk and KPI sockets in this network namespace."
    ),
    header_bytes: int = typer.Option(
        ETH_HEADER_BYTES,
        "--header-bytes",
        help="tbf: bytes of each packet the qdisc sees that the profile's rate does not count (14: the Ethernet "
        "header of an eth/veth device, so the rate is at IP level; 0 for a raw-IP device).",
    ),
) -> None:
    """Apply PROFILE with Linux tc: by default netem, each phase as `tc qdisc replace dev IFACE root netem ...`
    (restating every parameter) at its start, cleared at the end. Needs CAP_NET_ADMIN (and sch_netem for netem)."""
    from netem_profiles.tc import BACKENDS, check_tc_link, dry_run_text, run_apply

    if link not in DIRECTIONS:
        raise typer.BadParameter(f"expected uplink or downlink, got {link!r}", param_hint="--link")
    flags.choice(backend, "--backend", BACKENDS)
    flags.in_range(header_bytes, "--header-bytes", 0, 128, "bytes")
    prof = _profile(profile)
    try:
        check_tc_link(prof, link)
    except ProfileError as exc:
        typer.echo(f"error: apply: {exc}", err=True)
        raise typer.Exit(2) from None
    if dry_run:
        typer.echo(dry_run_text(prof, dev, link, backend=backend, netns=netns, header_bytes=header_bytes), nl=False)
        return
    kpi_a = hostport_flag(kpi_to, "--kpi-to")
    bulk_a = hostport_flag(bulk_to, "--bulk-to")
    failures = _run_with_signals(
        lambda stop: run_apply(
            prof, dev, link, tc=tc, start_at=start_at, kpi_to=kpi_a, bulk_to=bulk_a, stop_event=stop,
            backend=backend, netns=netns, header_bytes=header_bytes,
        )
    )  # fmt: skip
    raise typer.Exit(1 if failures else 0)


@app.command("queuecheck")
def queuecheck_command(
    profile: str = typer.Option("paper-latency", "--profile", help=PROFILE_HELP + " Its congestion phase is flown."),
    congestion_s: float | None = typer.Option(
        None, "--congestion-s", help="Fly the congestion phase this long (default: its own length, 20 s)."
    ),
    lead_s: float = typer.Option(2.0, "--lead-s", help="Idle link before the phase (the probes' base delay)."),
    tail_s: float = typer.Option(3.0, "--tail-s", help="Idle link after the phase (the queue drains)."),
    bulk_tick_ms: float = typer.Option(
        10.0,
        "--bulk-tick-ms",
        help="The bulk sender's wake-up period: 10 (the tc sidecar's: a burst of 3-4 datagrams every 10 ms) or 1 "
        "(one datagram about every 2.8 ms, as evenly as the relay's modelled bulk).",
    ),
    seed: int = typer.Option(1, "--seed", help="Seed of the relays' engines."),
    out: Path | None = typer.Option(None, "--json", help="Write every figure, the tc events and the table here."),
    prefix: str = typer.Option(
        "uavedge-qc", "--prefix", help="The namespaces' names start with PREFIX- (removed at the end, on error too)."
    ),
) -> None:
    """Fly PROFILE's congestion (its bulk into its uplink rate, with state-sized probes in the same queue) through a
    real kernel queue (tbf, two network namespaces joined by a veth pair) and, with the same datagrams at the same
    times, through the userspace relay; print the queueing delay (median, p95) and drops of each with the relative
    differences. Exit 1 if a comparable path is outside the bounds (delay 15 %, drops 20 %) or a flight is invalid,
    2 if namespaces cannot be made here (needs root). Removes its namespaces on exit."""
    from netem_profiles.netns import netns_problem
    from netem_profiles.queuecheck import CheckConfig, check_profile, run_check
    from uavedge import atomic

    try:
        cfg = CheckConfig(
            profile, congestion_s, lead_s, tail_s, bulk_tick_s=bulk_tick_ms / 1e3, seed=seed, prefix=prefix
        )
        check_profile(cfg)
    except (ValueError, ProfileError) as exc:
        typer.echo(f"error: queuecheck: {exc}", err=True)
        raise typer.Exit(2) from None
    problem = netns_problem()
    if problem is not None:
        typer.echo(f"error: queuecheck: {problem}", err=True)
        raise typer.Exit(2)
    result = asyncio.run(run_check(cfg))
    if out is not None:
        atomic.write_json(out, result)
    typer.echo(result["markdown"], nl=False)
    for v, s in result["summaries"].items():
        for p in s["problems"]:
            typer.echo(f"invalid {v} flight: {p}", err=True)
    typer.echo(json.dumps({"event": "queuecheck", "within": result["within"], "gating": result["gating"]}))
    raise typer.Exit(0 if result["ok"] else 1)


FORMATS = ("uccmisl", "mahimahi")


@app.command("import-trace")
def import_trace_command(
    paths: list[Path] = typer.Argument(
        ...,
        metavar="CSV | UPLINK DOWNLINK",
        help="uccmisl (default): a 5G measurement log in the uccmisl 5G data set format (columns "
        "Timestamp, SNR, PINGAVG, PINGLOSS, DL_bitrate, UL_bitrate; '-' = "
        "missing). mahimahi: an uplink and a downlink Mahimahi trace (one integer millisecond per line, each a "
        "1500-byte delivery opportunity).",
    ),
    out: Path = typer.Option(
        ...,
        "--out",
        help="The profile .toml to write; its trace CSV (uccmisl) or copies of both traces (mahimahi: .up and "
        ".down) are written next to it.",
    ),
    name: str | None = typer.Option(None, "--name", help="Profile name (default: the --out file's stem)."),
    start: float = typer.Option(0.0, "--start", help="Skip the first START seconds of the log."),
    duration: float | None = typer.Option(None, "--duration", help="Keep at most DURATION seconds."),
    rate_from_bitrate: bool = typer.Option(
        False,
        "--rate-from-bitrate",
        help="Turn DL/UL_bitrate into netem rate limits (they are used throughput, not capacity: off by default).",
    ),
    fmt: str = typer.Option(
        "uccmisl",
        "--format",
        help="The input format: uccmisl (one CSV) or mahimahi (UPLINK DOWNLINK traces: a profile with a "
        "mahimahi table, flown by the relay; tc cannot apply it).",
    ),
    delay_ms: int = typer.Option(
        0, "--delay-ms", min=0, help="mahimahi: one-way propagation delay in whole ms, each direction (as mm-delay)."
    ),
    uplink_queue: str = typer.Option(
        "infinite", "--uplink-queue", help="mahimahi: the uplink queue, infinite or droptail (as mm-link)."
    ),
    uplink_queue_args: str = typer.Option(
        "", "--uplink-queue-args", help="mahimahi: e.g. packets=100 or bytes=150000 (as mm-link)."
    ),
    downlink_queue: str = typer.Option(
        "infinite", "--downlink-queue", help="mahimahi: the downlink queue, infinite or droptail (as mm-link)."
    ),
    downlink_queue_args: str = typer.Option(
        "", "--downlink-queue-args", help="mahimahi: e.g. packets=100 or bytes=150000 (as mm-link)."
    ),
    sinr_db: float = typer.Option(
        20.0, "--sinr-db", help="mahimahi: the SINR the modem feed reports (a Mahimahi trace has no radio KPI)."
    ),
) -> None:
    """Turn a public 5G measurement log (uccmisl) or a Mahimahi trace pair into a trace-driven profile."""
    from netem_profiles.mahimahi import parse_queue
    from netem_profiles.trace import TraceError, import_mahimahi, import_uccmisl

    if fmt not in FORMATS:
        raise typer.BadParameter(f"expected one of {', '.join(FORMATS)}, got {fmt!r}", param_hint="--format")
    if fmt == "uccmisl":
        for flag, given in (
            ("--delay-ms", delay_ms != 0),
            ("--uplink-queue", uplink_queue != "infinite"),
            ("--uplink-queue-args", uplink_queue_args != ""),
            ("--downlink-queue", downlink_queue != "infinite"),
            ("--downlink-queue-args", downlink_queue_args != ""),
            ("--sinr-db", sinr_db != 20.0),
        ):
            if given:
                raise typer.BadParameter("only for --format mahimahi", param_hint=flag)
        if len(paths) != 1:
            raise typer.BadParameter(
                f"--format uccmisl takes one CSV, got {len(paths)} paths (two traces: --format mahimahi)",
                param_hint="CSV",
            )
        csv_path = paths[0]
        if not csv_path.is_file():
            raise typer.BadParameter(f"{csv_path}: no such file", param_hint="CSV")
        try:
            toml_p, csv_p = import_uccmisl(
                csv_path, out, name=name, start_s=start, duration_s=duration, rate_from_bitrate=rate_from_bitrate
            )
            prof = load_profile(toml_p)
        except (TraceError, ProfileError) as exc:
            typer.echo(f"import-trace: {exc}", err=True)
            raise typer.Exit(2) from None
        typer.echo(f"wrote {toml_p} and {csv_p}: {len(prof.phases)} rows, {prof.duration_s:g} s")
        return
    if len(paths) != 2:
        raise typer.BadParameter(
            f"--format mahimahi takes two traces, UPLINK DOWNLINK, got {len(paths)}", param_hint="UPLINK DOWNLINK"
        )
    for flag, given in (("--start", start != 0.0), ("--rate-from-bitrate", rate_from_bitrate)):
        if given:
            raise typer.BadParameter("only for --format uccmisl", param_hint=flag)
    queues = []
    for flag, kind, args in (
        ("--uplink-queue-args", uplink_queue, uplink_queue_args),
        ("--downlink-queue-args", downlink_queue, downlink_queue_args),
    ):
        try:
            queues.append(parse_queue(kind, args, flag.replace("-args", "")))
        except ProfileError as exc:
            raise typer.BadParameter(str(exc), param_hint=flag) from None
    try:
        toml_p, up_p, down_p = import_mahimahi(
            paths[0],
            paths[1],
            out,
            name=name,
            delay_ms=delay_ms,
            duration_s=duration,
            uplink_queue=queues[0],
            downlink_queue=queues[1],
            sinr_db=sinr_db,
        )
        prof = load_profile(toml_p)
    except (TraceError, ProfileError) as exc:
        typer.echo(f"import-trace: {exc}", err=True)
        raise typer.Exit(2) from None
    mm = prof.mahimahi
    assert mm is not None and mm.uplink is not None and mm.downlink is not None
    typer.echo(
        f"wrote {toml_p}, {up_p} and {down_p}: uplink {mm.uplink.mean_rate_bps / 1e6:.3g} Mbit/s mean, downlink "
        f"{mm.downlink.mean_rate_bps / 1e6:.3g} Mbit/s mean, mm-delay {mm.delay_ms} ms, {prof.duration_s:g} s"
    )


if __name__ == "__main__":  # pragma: no cover
    app()
    sys.exit(0)
