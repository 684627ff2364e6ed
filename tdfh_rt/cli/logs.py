"""The commands that read run logs: ``log info|recover``, ``replay`` (``tdfh_rt.logs.reader``) and
``report`` (``tdfh_rt.logs.report``); what they check and write: docs/logging.md. A missing,
truncated or foreign file exits 2 with one message; ``log info`` exits 1 on damage and
``replay --verify`` exits 1 when a command differs."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from tdfh_rt.errors import SetupError, UsageError
from tdfh_rt.fileio import backups_since, previous_note, writable_dir, writable_file


def register(sub) -> None:
    lg = sub.add_parser("log", help="inspect and repair run logs (MCAP)")
    lsub = lg.add_subparsers(dest="log_cmd", metavar="info|recover")
    i = lsub.add_parser("info", help="channels, counts, time range, drops")
    i.add_argument("file", metavar="FILE", help="run log (MCAP)")
    i.add_argument("--json", action="store_true", help="the figures as one JSON document")
    i.add_argument("--no-check", dest="check", action="store_false",
                   help="read only the summary at the end of the file; by default every chunk is "
                   "also decompressed and its CRC checked, and damage exits 1")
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
    _register_report(sub)


def _missing(parser):
    raise UsageError("log: give a subcommand (info FILE, recover IN OUT)")


def cmd_info(args) -> int:
    from tdfh_rt.logs import reader    # lazy: mcap and orjson kept off --help
    out = reader.info(args.file, check=args.check)
    chk = out.get("check")
    if args.json:
        print(json.dumps(out))
        return 1 if chk and not chk["ok"] else 0
    dur = "?" if out["duration_s"] is None else f"{out['duration_s']:.3f}"
    print(f"{out['file']}: {out['bytes'] / 1e6:.2f} MB, {out['messages']} messages, {dur} s")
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
    if not out["clean_end"]:
        print(f"  end: {reader.NO_CLEAN_END}")
    rec = out.get("recovered")
    if rec:
        print(f"  recovered from {rec.get('from')}: {rec.get('lost_ticks', '?')} tick(s) lost "
              f"in {rec.get('damaged', '?')} damaged stretch(es)")
    if chk is None:
        return 0
    if chk["ok"]:
        print(f"  check: OK, {chk['chunks']} chunk(s) decompressed and their CRCs match; "
              f"data CRC {chk['data_crc']}, summary CRC {chk['summary_crc']}")
        return 0
    print(f"  check: DAMAGED, {chk['chunks'] - chk['chunks_ok']} of {chk['chunks']} chunk(s) unreadable")
    for line in chk["problems"]:
        print(f"    {line}")
    print(f"  {reader.recover_hint(Path(out['file']))}")
    return 1


def cmd_recover(args) -> int:
    from tdfh_rt.logs import reader    # lazy: mcap and orjson kept off --help
    writable_file(args.dst, "log recover: OUT")   # up front, as every output path
    try:
        out = reader.recover(args.src, args.dst)
    except OSError as e:
        raise UsageError(f"log recover: {e.strerror}: {e.filename}") from None
    print(f"recovered {out['saved']} messages ({out['ticks']} ticks) into {out['out']}"
          + ("" if out["clean_end"] else f"; {reader.NO_CLEAN_END}"))
    if not out["lost"] and not out["notes"]:
        print("  no damage found: every chunk was intact")
    for line in out["lost"] + out["notes"]:
        print(f"  {line}")
    dropped = out["dropped_unknown_channel"] + out["dropped_undecodable"]
    if dropped:
        print(f"  {dropped} message(s) of intact chunks left out (a channel defined only in a lost "
              f"chunk, or data that does not decode)")
    if any(o["before_seq"] is not None and o["lost_ticks"] for o in out["losses"]):
        print("  replay --verify checks every tick kept: after a gap it takes the controller up "
              "from the logged states")
    return 0


def _gap_note(gaps) -> str:
    """What a verification did across lost records, for the OK line ('' when none were lost)."""
    if not gaps:
        return ""
    missing = sum(g["missing"] for g in gaps)
    unchecked = sum(g["unchecked"] for g in gaps)
    return (f" across {len(gaps)} gap(s) ({missing} tick(s) lost; the check took up again from the "
            f"logged controller states, {unchecked} ACTIVE tick(s) after the gaps used for that)")


def _verify_one(path: str, as_json: bool, named: bool) -> bool:
    """Verify one log and print its result (prefixed with its name when several are given)."""
    from tdfh_rt.logs import reader    # lazy: mcap and orjson kept off --help
    out = reader.verify(path)
    head = f"{path}: " if named else ""
    if as_json:
        print(json.dumps({"file": path, **out} if named else out))
    elif out["ok"]:
        changed = out.get("gain_changes")
        print(f"{head}OK: {out['ticks']} ACTIVE ticks of {out['controller']} reproduced bit for bit"
              + (f", with the run's {changed} gain change(s) (set_gain) repeated" if changed else "")
              + _gap_note(out["gaps"]) + ("" if out["clean_end"] else f"; {reader.NO_CLEAN_END}"))
    elif out.get("error"):
        print(f"{head}FAILED: {out['error']}" + (f"; {out['note']}" if out.get("note") else ""))
    else:
        fd = out["first_difference"]
        fields = ", ".join(f"{k} logged {v['logged']!r} replayed {v['replayed']!r}"
                           for k, v in fd["fields"].items())
        print(f"{head}FAILED at tick {fd['seq']} (t = {fd['t']:.3f} s): {fields}"
              + (f"; {out['note']}" if out.get("note") else ""))
    return bool(out["ok"])


def cmd_replay(args) -> int:
    from tdfh_rt.logs import reader    # lazy: mcap and orjson kept off --help
    if args.verify and (args.controller or args.config):
        raise UsageError("replay: --verify re-runs the logged controller; drop --controller/--config")
    if not args.verify and not (args.controller or args.config):
        raise UsageError("replay: give --verify, or --controller NAME / --config FILE for a what-if")
    if args.controller:
        from tdfh_rt.controllers import ALL_NAMES   # lazy: numpy kept off --help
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
            except SetupError as e:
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
    out = reader.what_if(args.file, args.controller, args.config)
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


def _register_report(sub) -> None:
    r = sub.add_parser("report", help="plots and an HTML summary of a run log (MCAP)")
    r.add_argument("file", metavar="FILE.mcap", help="run log")
    r.add_argument("--out", required=True, metavar="DIR", help="folder for the PNGs and index.html")
    r.add_argument("--json", action="store_true", help="print the summary as JSON")
    r.set_defaults(func=cmd_report)


def cmd_report(args) -> int:
    from tdfh_rt.logs import reader, report    # lazy: mcap, orjson and numpy kept off --help
    log = reader.load(args.file)   # a clear message before any folder is created
    out = writable_dir(args.out, "--out")
    before = set(os.listdir(out))
    summary = report.report(args.file, out, log=log)
    kept = backups_since(out, before)
    if args.json:
        json.dump(summary, sys.stdout, allow_nan=False, default=str)
        sys.stdout.write("\n")
    print(f"wrote {out / 'index.html'} and {len(report.FIGURES)} figures: {len(summary['runs'])} arm(s), "
          f"{summary['ticks']} ticks{previous_note(kept)}", file=sys.stderr)
    return 0
