"""Reading run logs back: ``tdfh-rt log info|recover`` and ``tdfh-rt replay`` (lifecycle side).

- ``log info FILE``: channels, message counts, time range, and the drops counted during the run.
- ``log recover IN OUT``: rewrite a truncated or unfinished file into a valid one, keeping every
  message of the complete chunks, and report how many were saved.
- ``replay FILE --verify``: re-run the logged controller config on the logged measurements and
  references and check every logged command bit for bit; exit 0, or exit 1 naming the first tick that
  differs and its fields.
- ``replay FILE --controller NAME | --config FILE``: the same data open-loop through other gains (the
  command differences), plus a closed-loop re-simulation from the logged initial state and disturbance
  schedule (the ISE change).
"""

from __future__ import annotations

import json
import math
import struct
import sys
from dataclasses import dataclass
from pathlib import Path

from tdfh_rt.mcaplog import CONFIG_TOPIC, EVENT_TOPIC, TICK_TOPIC
from tdfh_rt.record import FLAG_OVERRUN


class LogError(Exception):
    """A missing, truncated or foreign log file; the message says what to do."""


def _open(path: str | Path):
    p = Path(path)
    if not p.exists():
        raise LogError(f"{p}: no such file")
    if p.is_dir():
        raise LogError(f"{p}: is a folder, not an MCAP file")
    with open(p, "rb") as f:
        magic = f.read(8)
    if magic != b"\x89MCAP0\r\n":
        raise LogError(f"{p}: not an MCAP file (bad magic)")
    return p


def _reader_errors():
    from mcap import exceptions as E
    return (E.McapError, struct.error, EOFError, ValueError, KeyError)


def _summary_or_hint(p: Path):
    from mcap.reader import make_reader
    with open(p, "rb") as f:
        try:
            reader = make_reader(f)
            summary = reader.get_summary()
        except _reader_errors() as e:
            raise LogError(f"{p}: unfinished or truncated MCAP ({type(e).__name__}); "
                           f"rewrite it with: tdfh-rt log recover {p} FIXED.mcap") from None
    if summary is None:
        raise LogError(f"{p}: no summary section (unfinished file); "
                       f"rewrite it with: tdfh-rt log recover {p} FIXED.mcap")
    return summary


def _metadata(reader) -> dict[str, dict]:
    return {m.name: dict(m.metadata) for m in reader.iter_metadata()}


def info(path) -> dict:
    """Channels, counts, time range and the writer's drop counters."""
    from mcap.reader import make_reader
    p = _open(path)
    summary = _summary_or_hint(p)
    st = summary.statistics
    channels = {}
    for cid, ch in summary.channels.items():
        sch = summary.schemas.get(ch.schema_id)
        channels[ch.topic] = {"messages": st.channel_message_counts.get(cid, 0) if st else None,
                              "encoding": ch.message_encoding, "schema": sch.name if sch else None}
    with open(p, "rb") as f:
        try:
            meta = _metadata(make_reader(f))
        except _reader_errors():
            meta = {}
    run = meta.get("tdfh-rt", {})
    end = meta.get("tdfh-rt-summary", {})
    out = {"file": str(p), "bytes": p.stat().st_size, "channels": channels,
           "messages": st.message_count if st else None,
           "start_ns": st.message_start_time if st else None,
           "end_ns": st.message_end_time if st else None,
           "duration_s": ((st.message_end_time - st.message_start_time) / 1e9) if st else None,
           "run": run,
           "drops": {"gaps": int(end.get("gaps", 0)), "missing": int(end.get("missing", 0)),
                     "skipped": int(end.get("skipped", 0)), "skipped_ticks": int(end.get("skipped_ticks", 0)),
                     "nulls": int(end.get("nulls", 0))} if end else None}
    if TICK_TOPIC not in channels:
        raise LogError(f"{p}: an MCAP file, but not a tdfh-rt run log (no {TICK_TOPIC} channel)")
    return out


def recover(src, dst) -> dict:
    """Copy every message that survives in ``src`` into a new, finished file ``dst``."""
    from mcap.reader import NonSeekingReader
    from mcap.writer import CompressionType, Writer
    p = _open(src)
    out = Path(dst)
    if out.resolve() == p.resolve():
        raise LogError("log recover: OUT must differ from IN (nothing already written is overwritten)")
    if out.exists():
        raise LogError(f"log recover: {out} exists; choose a new file name")
    tmp = out.with_name(out.name + ".partial")
    saved = 0
    error = ""
    schema_map: dict[int, int] = {}
    chan_map: dict[int, int] = {}
    meta: list = []
    with open(p, "rb") as fin, open(tmp, "wb") as fout:
        w = Writer(fout, chunk_size=1 << 20, compression=CompressionType.ZSTD)
        w.start(profile="", library="tdfh-rt recover")
        reader = NonSeekingReader(fin, record_size_limit=1 << 28)
        try:
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                if schema is not None and schema.id not in schema_map:
                    schema_map[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
                if channel.id not in chan_map:
                    chan_map[channel.id] = w.register_channel(
                        channel.topic, channel.message_encoding,
                        schema_map.get(channel.schema_id, 0), dict(channel.metadata))
                w.add_message(chan_map[channel.id], log_time=message.log_time,
                              publish_time=message.publish_time, sequence=message.sequence,
                              data=message.data)
                saved += 1
        except _reader_errors() as e:
            error = f"{type(e).__name__}"
        # metadata of the original, when it is readable from the start of the file
        try:
            fin.seek(0)
            from mcap.reader import NonSeekingReader as NR
            for m in NR(fin, record_size_limit=1 << 28).iter_metadata():
                meta.append((m.name, dict(m.metadata)))
        except _reader_errors():
            pass
        for name, data in meta:
            w.add_metadata(name, data)
        w.add_metadata("tdfh-rt-recovered", {"from": p.name, "messages": str(saved),
                                             "stopped_at": error or "end of file"})
        w.finish()
    tmp.replace(out)
    return {"in": str(p), "out": str(out), "saved": saved, "stopped_at": error or "end of file"}


# ------------------------------------------------------------------------------------------ reading

@dataclass
class RunLog:
    path: Path
    config: dict
    ticks: list[dict]
    events: list[dict]
    meta: dict


def load(path) -> RunLog:
    """Read a whole run log (ticks in sequence order)."""
    from mcap.reader import make_reader
    p = _open(path)
    _summary_or_hint(p)
    ticks: list[dict] = []
    events: list[dict] = []
    config = None
    meta = {}
    with open(p, "rb") as f:
        reader = make_reader(f)
        try:
            meta = _metadata(reader)
            for _, channel, message in reader.iter_messages(log_time_order=False):
                if channel.topic == TICK_TOPIC:
                    ticks.append(json.loads(message.data))
                elif channel.topic == EVENT_TOPIC:
                    events.append(json.loads(message.data))
                elif channel.topic == CONFIG_TOPIC and config is None:
                    config = json.loads(message.data)
        except _reader_errors() as e:
            raise LogError(f"{p}: cannot be read ({type(e).__name__}); try tdfh-rt log recover") from None
    if config is None or not ticks:
        raise LogError(f"{p}: not a tdfh-rt run log (no {CONFIG_TOPIC} or no {TICK_TOPIC} messages)")
    ticks.sort(key=lambda d: d["seq"])
    return RunLog(p, config, ticks, events, meta)


def _config_of(log: RunLog):
    from tdfh_rt.config import ConfigError, ScenarioConfig, validate_config
    try:
        cfg = validate_config(log.config["config"], source=f"{log.path} {CONFIG_TOPIC}")
        scen = ScenarioConfig.model_validate(log.config["scenario"])
    except ConfigError:
        raise
    except Exception as e:
        raise LogError(f"{log.path}: the logged config does not validate: {e}") from None
    return cfg, scen


_COMPARED = ("u_theta", "u_psi", "u_theta_raw", "u_psi_raw")


def _run_open_loop(log: RunLog, controller):
    """Feed the logged measurements through ``controller`` tick by tick; yields (tick, outputs)."""
    step = controller.step
    prev_state = None
    for d in log.ticks:
        active = d["state"] == 2
        if active and prev_state != 2:
            controller.reset()
        prev_state = d["state"]
        if not active:
            continue
        if d["theta"] is None or d["psi"] is None:
            yield d, None
            continue
        step(d["theta"], d["psi"], d["theta_ref"], d["theta_ref_d"], d["theta_ref_dd"], d["psi_ref"],
             d["psi_ref_d"], d["psi_ref_dd"], d["phi"])
        yield d, (controller.u_theta, controller.u_psi, controller.u_theta_raw, controller.u_psi_raw)


def verify(path) -> dict:
    """Bit-for-bit check of every logged ACTIVE command against a re-run of the logged controller."""
    from tdfh_rt.controllers import make_controller
    log = load(path)
    cfg, _ = _config_of(log)
    name = log.config["controller"]
    # A jump into a record flagged FLAG_OVERRUN is the loop skipping slots after a late wake: it
    # did not tick, so the controller did not step and the replay goes on. Any other jump is a lost
    # record, after which the controller's state cannot be rebuilt.
    t = log.ticks
    gaps = [(a["seq"], b["seq"]) for a, b in zip(t, t[1:])
            if b["seq"] != a["seq"] + 1 and not (b["seq"] > a["seq"] and (b.get("flags") or 0) & FLAG_OVERRUN)]
    if gaps:
        a, b = gaps[0]
        return {"ok": False, "ticks": 0, "first_difference": None,
                "error": f"the log has {len(gaps)} gap(s) (first after tick {a}: {b - a - 1} missing); "
                         "a bit-for-bit replay needs every tick"}
    ctrl = make_controller(name, cfg)
    n = 0
    for d, out in _run_open_loop(log, ctrl):
        n += 1
        logged = tuple(d[k] for k in _COMPARED)
        if out is None or any(not (a == b or (a != a and b is None)) for a, b in zip(out, logged)):
            diffs = {k: {"logged": lv, "replayed": rv} for k, lv, rv in
                     zip(_COMPARED, logged, out or (None,) * 4) if lv != rv}
            return {"ok": False, "ticks": n, "first_difference": {"seq": d["seq"], "t": d["t"],
                                                                   "fields": diffs}}
    return {"ok": True, "ticks": n, "controller": name, "first_difference": None}


def what_if(path, controller: str | None = None, config_file: str | None = None) -> dict:
    """Open-loop command differences with other gains, and the closed-loop ISE change."""
    from tdfh_rt.config import deep_merge, read_toml, validate_config
    from tdfh_rt.controllers import make_controller
    from tdfh_rt.sim import simulate
    log = load(path)
    cfg, scen = _config_of(log)
    base_name = log.config["controller"]
    new_cfg = cfg
    if config_file:
        new_cfg = validate_config(deep_merge(cfg.model_dump(mode="json"), read_toml(config_file)),
                                  source=str(config_file))
    new_name = controller or base_name
    ctrl = make_controller(new_name, new_cfg)
    sq = [0.0, 0.0]
    mx = [0.0, 0.0]
    n = 0
    for d, out in _run_open_loop(log, ctrl):
        if out is None:
            continue
        for i, key in enumerate(("u_theta", "u_psi")):
            diff = out[i] - d[key]
            sq[i] += diff * diff
            mx[i] = max(mx[i], abs(diff))
        n += 1
    open_loop = {"ticks": n,
                 "rms_diff_u_theta": math.sqrt(sq[0] / n) if n else None,
                 "rms_diff_u_psi": math.sqrt(sq[1] / n) if n else None,
                 "max_diff_u_theta": mx[0], "max_diff_u_psi": mx[1]}
    case = int(log.config.get("case", 1))
    seed = int(log.config.get("seed", 0))
    active = sum(1 for d in log.ticks if d["state"] == 2)
    duration = active * cfg.loop.period
    base = simulate(cfg, scen, case, base_name, seed=seed, duration=duration)
    new = simulate(new_cfg, scen, case, new_name, seed=seed, duration=duration)
    closed = {"duration_s": duration, "case": case,
              "ise_theta": {"logged_controller": base["ise_theta"], "new": new["ise_theta"]},
              "ise_psi": {"logged_controller": base["ise_psi"], "new": new["ise_psi"]}}
    return {"logged_controller": base_name, "controller": new_name,
            "config": str(config_file) if config_file else None,
            "open_loop": open_loop, "closed_loop_resim": closed}


# ---------------------------------------------------------------------------------------- CLI

def register(sub) -> None:
    lg = sub.add_parser("log", help="inspect and repair run logs (MCAP)")
    lsub = lg.add_subparsers(dest="log_cmd", metavar="info|recover")
    i = lsub.add_parser("info", help="channels, counts, time range, drops")
    i.add_argument("file", metavar="FILE", help="run log (MCAP)")
    i.add_argument("--json", action="store_true", help="the figures as one JSON document")
    i.set_defaults(func=cmd_info)
    r = lsub.add_parser("recover", help="rewrite a truncated or unfinished log into a valid one")
    r.add_argument("src", metavar="IN", help="the damaged or unfinished log")
    r.add_argument("dst", metavar="OUT", help="the new file (never overwritten)")
    r.set_defaults(func=cmd_recover)
    lg.set_defaults(func=lambda a: _missing(lg))

    rp = sub.add_parser("replay", help="re-run a logged run: --verify, or what-if with other gains")
    rp.add_argument("files", nargs="+", metavar="FILE",
                    help="run log(s); --verify takes several and reports each")
    g = rp.add_mutually_exclusive_group()
    g.add_argument("--verify", action="store_true", help="check every logged command bit for bit")
    rp.add_argument("--controller", metavar="NAME", help="what-if: another controller")
    rp.add_argument("--config", metavar="FILE", help="what-if: config overrides (TOML)")
    rp.add_argument("--json", action="store_true",
                    help="the result as JSON (with --verify and several files: one line per file)")
    rp.set_defaults(func=cmd_replay)


def _missing(parser):
    from tdfh_rt.cli import UsageError
    raise UsageError("log: give a subcommand (info FILE, recover IN OUT)")


def _guard(fn):
    from tdfh_rt.cli import UsageError
    try:
        return fn()
    except LogError as e:
        raise UsageError(str(e)) from None


def cmd_info(args) -> int:
    out = _guard(lambda: info(args.file))
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"{out['file']}: {out['bytes'] / 1e6:.2f} MB, {out['messages']} messages, "
          f"{out['duration_s']:.3f} s")
    for topic, c in out["channels"].items():
        print(f"  {topic:<14} {c['messages']:>9} messages  ({c['encoding']}, {c['schema']})")
    run = out["run"]
    if run:
        print("  run: " + ", ".join(f"{k} {run[k]}" for k in ("scenario", "case", "controller", "backend",
                                                              "git", "host") if k in run))
    d = out["drops"]
    print(f"  drops during the run: {d['missing']} record(s) in {d['gaps']} gap(s); "
          f"{d['skipped_ticks']} slot(s) skipped by the loop after late wakes" if d
          else "  drops: unknown (no end-of-run summary: the run did not finish cleanly)")
    return 0


def cmd_recover(args) -> int:
    from tdfh_rt.cli import UsageError
    try:
        out = recover(args.src, args.dst)
    except LogError as e:
        raise UsageError(str(e)) from None
    except OSError as e:
        raise UsageError(f"log recover: {e.strerror}: {e.filename}") from None
    print(f"recovered {out['saved']} messages into {out['out']} (input ended: {out['stopped_at']})")
    return 0


def _verify_one(path: str, as_json: bool, named: bool) -> bool:
    """Verify one log and print its result (prefixed with its name when several are given)."""
    out = _guard(lambda: verify(path))
    head = f"{path}: " if named else ""
    if as_json:
        print(json.dumps({"file": path, **out} if named else out))
    elif out["ok"]:
        print(f"{head}OK: {out['ticks']} ACTIVE ticks of {out['controller']} reproduced bit for bit")
    elif out.get("error"):
        print(f"{head}FAILED: {out['error']}")
    else:
        fd = out["first_difference"]
        fields = ", ".join(f"{k} logged {v['logged']!r} replayed {v['replayed']!r}"
                           for k, v in fd["fields"].items())
        print(f"{head}FAILED at tick {fd['seq']} (t = {fd['t']:.3f} s): {fields}")
    return bool(out["ok"])


def cmd_replay(args) -> int:
    from tdfh_rt.cli import UsageError
    if args.verify and (args.controller or args.config):
        raise UsageError("replay: --verify re-runs the logged controller; drop --controller/--config")
    if not args.verify and not (args.controller or args.config):
        raise UsageError("replay: give --verify, or --controller NAME / --config FILE for a what-if")
    if args.controller:
        from tdfh_rt.controllers import ALL_NAMES
        if args.controller not in ALL_NAMES:
            raise UsageError(f"--controller: unknown controller '{args.controller}' "
                             f"(allowed: {', '.join(ALL_NAMES)})")
    if args.verify:
        if len(args.files) == 1:
            return 0 if _verify_one(args.files[0], args.json, False) else 1
        failed = unreadable = 0
        for path in args.files:      # every file gets its answer, even after a bad one
            try:
                failed += not _verify_one(path, args.json, True)
            except UsageError as e:
                unreadable += 1
                print(f"{path}: error: {e}", file=sys.stderr)
        if not args.json:
            print(f"{len(args.files) - failed - unreadable} of {len(args.files)} file(s) "
                  "reproduced bit for bit")
        return 2 if unreadable else 1 if failed else 0
    if len(args.files) > 1:
        raise UsageError(f"replay: a what-if takes one file ({len(args.files)} given); "
                         "only --verify takes several")
    args.file = args.files[0]
    out = _guard(lambda: what_if(args.file, args.controller, args.config))
    if args.json:
        print(json.dumps(out))
        return 0
    ol, cl = out["open_loop"], out["closed_loop_resim"]
    print(f"what-if: {out['logged_controller']} -> {out['controller']}"
          + (f" with {out['config']}" if out["config"] else ""))
    print(f"  open loop on the logged data ({ol['ticks']} ticks): U difference rms "
          f"{ol['rms_diff_u_theta']:.4g} / {ol['rms_diff_u_psi']:.4g}, max {ol['max_diff_u_theta']:.4g} / "
          f"{ol['max_diff_u_psi']:.4g} % PWM (theta / psi)")
    print(f"  closed-loop re-simulation, case {cl['case']}, {cl['duration_s']:.1f} s: ISE theta "
          f"{cl['ise_theta']['logged_controller']:.4g} -> {cl['ise_theta']['new']:.4g}, psi "
          f"{cl['ise_psi']['logged_controller']:.4g} -> {cl['ise_psi']['new']:.4g}")
    return 0
