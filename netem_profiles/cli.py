"""``uavedge netem``: list, show, relay (userspace backend), apply (tc backend), import-trace."""

from __future__ import annotations

import asyncio
import contextlib
import json
import signal
import sys
from pathlib import Path

import typer

from netem_profiles.profile import Profile, ProfileError, list_profiles, load_profile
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
    if as_json:
        out = {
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
                    "uplink": " ".join(render_args(s.state.uplink)),
                    "downlink": " ".join(render_args(s.state.downlink)),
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
        typer.echo(f"    uplink:   {' '.join(render_args(st.uplink))}")
        typer.echo(f"    downlink: {' '.join(render_args(st.downlink))}")


def _run_with_signals(coro_factory) -> object:
    async def main():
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
) -> None:
    """Userspace UDP relay applying PROFILE: UAV-to-edge datagrams get the uplink impairments, edge-to-UAV the
    downlink ones (netem semantics). Payload-agnostic. Stops cleanly on SIGTERM/SIGINT and prints a JSON
    stats line to stderr."""
    from netem_profiles.relay import run_relay

    prof = _profile(profile)
    listen_a = hostport_flag(listen, "--listen")
    edge_a = hostport_flag(edge, "--edge")
    kpi_a = hostport_flag(kpi_to, "--kpi-to")
    try:
        _run_with_signals(
            lambda stop: run_relay(prof, listen_a, edge_a, kpi_to=kpi_a, seed=seed, start_at=start_at, stop_event=stop)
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
) -> None:
    """Apply PROFILE with Linux tc netem: each phase as `tc qdisc replace dev IFACE root netem ...` (restating
    every parameter) at its start, cleared at the end. Needs CAP_NET_ADMIN and the sch_netem module."""
    from netem_profiles.tc import dry_run_text, run_apply

    if link not in ("uplink", "downlink"):
        raise typer.BadParameter(f"expected uplink or downlink, got {link!r}", param_hint="--link")
    prof = _profile(profile)
    if dry_run:
        typer.echo(dry_run_text(prof, dev, link), nl=False)
        return
    kpi_a = hostport_flag(kpi_to, "--kpi-to")
    bulk_a = hostport_flag(bulk_to, "--bulk-to")
    failures = _run_with_signals(
        lambda stop: run_apply(prof, dev, link, tc=tc, start_at=start_at, kpi_to=kpi_a, bulk_to=bulk_a, stop_event=stop)
    )
    raise typer.Exit(1 if failures else 0)


@app.command("import-trace")
def import_trace_command(
    csv_path: Path = typer.Argument(
        ...,
        help="A 5G measurement log in the uccmisl 5G data set format (columns "
        "Timestamp, SNR, PINGAVG, PINGLOSS, DL_bitrate, UL_bitrate; '-' = "
        "missing).",
    ),
    out: Path = typer.Option(..., "--out", help="The profile .toml to write; its trace CSV is written next to it."),
    name: str | None = typer.Option(None, "--name", help="Profile name (default: the --out file's stem)."),
    start: float = typer.Option(0.0, "--start", help="Skip the first START seconds of the log."),
    duration: float | None = typer.Option(None, "--duration", help="Keep at most DURATION seconds."),
    rate_from_bitrate: bool = typer.Option(
        False,
        "--rate-from-bitrate",
        help="Turn DL/UL_bitrate into netem rate limits (they are used throughput, not capacity: off by default).",
    ),
) -> None:
    """Turn a public 5G measurement log into a trace-driven profile (TOML + CSV)."""
    from netem_profiles.trace import TraceError, import_uccmisl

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


if __name__ == "__main__":  # pragma: no cover
    app()
    sys.exit(0)
