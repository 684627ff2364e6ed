"""The README is a contract: every command block of README.md and of the quick examples in docs/
runs, exactly as written, in a fresh copy of the repository, and ends as documented.

Each ```sh block runs as one bash script (job control on, so ``&`` starts a job a person could stop
with Ctrl-C) in a fresh copy of the tracked files, with the installed package's venv first on PATH
and as ``.venv`` of the copy, a private ``$XDG_RUNTIME_DIR`` and ``$HOME``. A line's outcome is exit
code 0 unless the markdown says otherwise in an HTML comment (invisible on GitHub) just above the
block, one or more of:

    <!-- readme-test: skip: REASON -->                the whole block
    <!-- readme-test: slow -->                        the whole block takes tens of seconds
    <!-- readme-test: line N: skip: REASON -->        one line (N counts from 1 in the block)
    <!-- readme-test: line N: ci: REASON -->          not run here; must appear verbatim in .ci/run
    <!-- readme-test: line N: needs PROGRAM -->       skipped with a reason where PROGRAM is missing
    <!-- readme-test: line N: exit K -->              the documented exit code
    <!-- readme-test: line N: writes GLOB -->         a file the line writes (relative to the copy)
    <!-- readme-test: line N: wait-for PATH -->       wait for PATH before the next line (what the
                                                      person waits for: e.g. the emulator's pty)
    <!-- readme-test: line N: interrupt-after S: REASON -->  a run until stopped: Ctrl-C after S s
    <!-- readme-test: line N: job-ends-within S -->   the line's ``&`` job must end by itself
    <!-- readme-test: line N: job-exit K -->          the exit code of the line's ``&`` job
    <!-- readme-test: line N: installed: PART -->     a set-up line: the venv and install steps are
                                                      CI's (.ci/run); PART, the line's end, runs here
                                                      with the installed package as .venv

Directives on one line are separated by ``;``. A job still running when the block ends gets Ctrl-C
(SIGINT to its process group) and must then exit 0 (or its ``job-exit``). Ctrl-C of an ACTIVE run
is an operator stop: it latches FAILSAFE, exit 3. A slow block that fails because a real-time
flight in it ended in the stale-sample failsafe (a starved machine delivered the MCU's samples
late) runs once more, in a fresh copy; its second result is the answer.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = ["README.md", "docs/operator-guide.md", "docs/hil.md", "docs/daemon.md", "docs/foxglove.md"]
VENV_BIN = Path(sys.executable).parent
DIRECTIVE = re.compile(r"^\s*<!--\s*readme-test:\s*(.*?)\s*-->\s*$")
FENCE = re.compile(r"^(\s*)```(\S*)\s*$")


@dataclass
class Line:
    n: int
    text: str
    skip: str = ""
    ci: str = ""
    needs: list[str] = field(default_factory=list)
    exit: int = 0
    writes: list[str] = field(default_factory=list)
    wait_for: str = ""
    interrupt_after: float = 0.0
    job_ends_within: float = 0.0
    job_exit: int = 0
    installed: str = ""

    @property
    def command(self) -> str:
        """What runs: the line, or with ``installed`` the part after the venv and install steps."""
        return self.installed or self.text


@dataclass
class Block:
    doc: str
    lineno: int
    lines: list[Line]
    skip: str = ""
    slow: bool = False

    @property
    def id(self) -> str:
        return f"{self.doc}:{self.lineno}"


class DirectiveError(ValueError):
    pass


def _apply(block: Block, text: str, where: str) -> None:
    m = re.match(r"line (\d+):\s*(.*)$", text)
    if not m:
        if text == "slow":
            block.slow = True
        elif text.startswith("skip:"):
            block.skip = text[5:].strip()
        else:
            raise DirectiveError(f"{where}: unknown block directive '{text}'")
        return
    n = int(m.group(1))
    if not 1 <= n <= len(block.lines):
        raise DirectiveError(f"{where}: line {n} is not in the block ({len(block.lines)} lines)")
    line = block.lines[n - 1]
    if not line.text.strip() or line.text.lstrip().startswith("#"):   # a miscounted line number
        raise DirectiveError(f"{where}: line {n} of the block is blank or a comment: nothing runs there")
    parts = [p.strip() for p in m.group(2).split(";")]
    for i, part in enumerate(parts):
        key, _, rest = part.partition(" ")
        key = key.rstrip(":")
        if key in ("skip", "ci"):        # the reason is the rest of the comment, ';' included
            part = "; ".join(parts[i:])
            setattr(line, key, part.split(":", 1)[1].strip())
            if not getattr(line, key):
                raise DirectiveError(f"{where}: '{key}' needs a reason")
            break
        elif key == "needs":
            line.needs.append(rest.strip())
        elif key == "exit":
            line.exit = int(rest)
        elif key == "writes":
            line.writes.append(rest.strip())
        elif key == "wait-for":
            line.wait_for = rest.strip()
        elif key == "interrupt-after":
            seconds, _, _reason = rest.partition(":")
            line.interrupt_after = float(seconds)
        elif key == "job-ends-within":
            line.job_ends_within = float(rest)
        elif key == "job-exit":
            line.job_exit = int(rest)
        elif key == "installed":
            line.installed = part.split(":", 1)[1].strip()
            if not line.text.rstrip().endswith("&& " + line.installed):
                raise DirectiveError(f"{where}: line {n} does not end with '&& {line.installed}'")
        else:
            raise DirectiveError(f"{where}: unknown line directive '{part}'")
        if key in ("skip", "ci", "interrupt-after") and not part.partition(":")[2].strip():
            raise DirectiveError(f"{where}: '{key}' needs a reason")


def parse(doc: str, text: str) -> list[Block]:
    """The ```sh blocks of a markdown text with their directives."""
    out: list[Block] = []
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m or not m.group(2):
            i += 1
            continue
        indent, lang = m.group(1), m.group(2)
        start = i
        body = []
        i += 1
        while i < len(lines) and not re.match(rf"^{indent}```\s*$", lines[i]):
            body.append(lines[i][len(indent):] if lines[i].startswith(indent) else lines[i])
            i += 1
        i += 1
        if lang != "sh":
            continue
        block = Block(doc, start + 1, [Line(k + 1, t) for k, t in enumerate(body)])
        j = start - 1
        directives = []
        while j >= 0 and DIRECTIVE.match(lines[j]):
            directives.insert(0, (j + 1, DIRECTIVE.match(lines[j]).group(1)))
            j -= 1
        for lineno, d in directives:
            _apply(block, d, f"{doc}:{lineno}")
        out.append(block)
    return out


def all_blocks() -> list[Block]:
    blocks = []
    for doc in DOCS:
        blocks += parse(doc, (ROOT / doc).read_text())
    return blocks


def fresh_copy(dest: Path) -> Path:
    """The tracked files, as a fresh clone has them (no logs/, run/ or build output)."""
    files = subprocess.run(["git", "-C", str(ROOT), "ls-files", "-z"], capture_output=True, check=True
                           ).stdout.decode().split("\0")
    for name in filter(None, files):
        src = ROOT / name
        if not src.is_file():
            continue
        target = dest / name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, target)
    (dest / ".venv").symlink_to(VENV_BIN.parent)
    return dest


def _script(block: Block, work: Path, results: Path) -> str:
    """The block as a bash script that records each line's exit code and each job's end."""
    out = ["set -m", f"exec 3>>'{results}'", "_jobs=''"]
    for line in block.lines:
        if line.skip or line.ci or not line.text.strip() or line.text.lstrip().startswith("#"):
            continue
        out.append(f"echo '@@ line {line.n}' >&2; _bang=${{!:-none}}")
        if line.interrupt_after:
            # run until stopped: started as a job so that Ctrl-C (SIGINT) reaches its process group
            out += ["(", f"exec {line.command}", ") &",
                    f"_p=$!; (sleep {line.interrupt_after}; kill -INT -- -$_p) >/dev/null 2>&1 & _w=$!",
                    f"wait $_p; echo \"rc {line.n} $?\" >&3; kill $_w 2>/dev/null; wait $_w 2>/dev/null"]
        else:
            out += [line.command,
                    f"_rc=$?; echo \"rc {line.n} $_rc\" >&3",
                    f"if [ \"${{!:-none}}\" != \"$_bang\" ]; then _jobs=\"$_jobs {line.n}:$!\"; "
                    f"echo \"job {line.n} $!\" >&3; fi"]
        if line.wait_for:
            out.append(f"for _i in $(seq 600); do [ -e '{line.wait_for}' ] && break; sleep 0.05; done")
    # the jobs: wait for those that must end by themselves, then Ctrl-C the rest and collect them
    limits = {line.n: line.job_ends_within for line in block.lines}
    out.append("for _j in $_jobs; do _n=${_j%%:*}; _p=${_j#*:}; case $_n in")
    for n, s in limits.items():
        if s:
            out.append(f"  {n}) for _i in $(seq {int(s * 20)}); do kill -0 $_p 2>/dev/null || break; "
                       f"sleep 0.05; done;;")
    out.append("esac; if kill -0 $_p 2>/dev/null; then echo \"interrupted $_n\" >&3; "
               "kill -INT -- -$_p 2>/dev/null; fi; "
               "(sleep 30; kill -KILL -- -$_p) >/dev/null 2>&1 & _w=$!; wait $_p; echo \"jobrc $_n $?\" >&3; "
               "kill $_w 2>/dev/null; done")
    return "\n".join(out) + "\n"


def _kill_session(sid: int) -> None:
    """Whatever is left of the block's processes (they all share its session)."""
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            if int((d / "stat").read_text().rsplit(")", 1)[1].split()[3]) == sid:
                os.kill(int(d.name), signal.SIGKILL)
        except (OSError, ValueError, IndexError):
            pass


def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def run_block(block: Block, tmp: Path, timeout: float = 900) -> dict:
    work = fresh_copy(tmp / "repo")
    results = tmp / "results.txt"
    results.touch()
    home = tmp / "home"
    (home / "xdg").mkdir(parents=True)
    os.chmod(home / "xdg", 0o700)
    env = {k: v for k, v in os.environ.items()
           if k not in ("INVOCATION_ID", "NOTIFY_SOCKET", "VIRTUAL_ENV", "PYTHONPATH", "TDFH_CTL_SOCKET")}
    env.update(PATH=f"{VENV_BIN}:{env.get('PATH', '/usr/bin:/bin')}", HOME=str(home),
               XDG_RUNTIME_DIR=str(home / "xdg"), PYTHONDONTWRITEBYTECODE="1")
    (tmp / "block.sh").write_text(_script(block, work, results))
    # Ctrl-C as at a terminal: a runner started in the background of a script (nohup ... &) passes
    # SIGINT on as ignored, and an ignored signal stays ignored in every child (`sleep` then ignores it)
    p = subprocess.Popen(["bash", str(tmp / "block.sh")], cwd=work, env=env, stdin=subprocess.DEVNULL,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                         preexec_fn=_default_sigint)
    try:
        out, err = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        _kill_session(p.pid)
        out, err = p.communicate()
        raise AssertionError(f"{block.id}: still running after {timeout} s\n{err[-3000:]}")
    finally:
        _kill_session(p.pid)
    rcs, jobs, jobrcs, interrupted = {}, {}, {}, set()
    for row in results.read_text().splitlines():
        kind, n, *rest = row.split()
        if kind == "rc":
            rcs[int(n)] = int(rest[0])
        elif kind == "job":
            jobs[int(n)] = int(rest[0])
        elif kind == "jobrc":
            jobrcs[int(n)] = int(rest[0])
        elif kind == "interrupted":
            interrupted.add(int(n))
    return {"work": work, "out": out, "err": err, "rc": rcs, "jobs": jobs, "jobrc": jobrcs,
            "interrupted": interrupted}


def _output_of(err: str, n: int) -> str:
    part = err.split(f"@@ line {n}\n", 1)
    return part[1].split("@@ line ", 1)[0] if len(part) == 2 else err


BLOCKS = all_blocks()


def _param(b: Block):
    marks = [pytest.mark.slow] if b.slow else []
    return pytest.param(b, id=b.id, marks=marks)


@pytest.mark.parametrize("block", [_param(b) for b in BLOCKS])
def test_command_block_runs_as_documented(block, tmp_path):
    if block.skip:
        pytest.skip(f"{block.id}: {block.skip}")
    for line in block.lines:
        if line.ci:
            ci = (ROOT / ".ci" / "run").read_text().splitlines()
            assert line.text in ci, f"{block.id} line {line.n} is what CI runs, but .ci/run lacks it"
        for prog in line.needs:
            if not shutil.which(prog):
                line.skip = f"{prog} is not installed"
    runnable = [ln for ln in block.lines if not (ln.skip or ln.ci) and ln.text.strip()
                and not ln.text.lstrip().startswith("#")]
    if not runnable:
        pytest.skip(f"{block.id}: every line is marked: "
                    + "; ".join(f"line {ln.n}: {ln.skip or ln.ci}" for ln in block.lines))
    r, problems, _ = outcome(block, runnable, tmp_path)
    assert "Traceback" not in r["err"], r["err"][-4000:]
    assert not problems, f"{block.id}:\n" + "\n".join(problems)


#: what a real-time flight prints when a starved machine delivered its MCU samples late
STALLED = "FAILSAFE (stale sample)"


def outcome(block: Block, runnable, tmp: Path) -> tuple[dict, list[str], int]:
    """``run_block`` and what differs from the documentation: (result, problems, runs). A slow block
    whose real-time flight the machine starved (the MCU's samples came late and the daemon's
    stale-sample failsafe tripped, as it must) measures real-time behaviour, so it gets one retry,
    as .ci/run gives the long HIL flight."""
    r = run_block(block, tmp)
    problems = _problems(runnable, r)
    if problems and block.slow and STALLED in r["err"]:
        again = tmp / "again"
        again.mkdir()
        r = run_block(block, again)
        return r, _problems(runnable, r), 2
    return r, problems, 1


def _problems(runnable, r) -> list[str]:
    """What differs from the documented behaviour of each line in the result ``r`` of ``run_block``."""
    problems = []
    for line in runnable:
        rc = r["rc"].get(line.n)
        if rc != line.exit:
            problems.append(f"line {line.n} `{line.text}` exited {rc}, documented {line.exit}:\n"
                            f"{_output_of(r['err'], line.n)[-2000:]}")
        for pattern in line.writes:
            if not list(r["work"].glob(pattern)):
                problems.append(f"line {line.n} `{line.text}` wrote no {pattern}")
        if line.n in r["jobs"]:
            if line.job_ends_within and line.n in r["interrupted"]:
                problems.append(f"line {line.n}: its job did not end by itself within "
                                f"{line.job_ends_within} s")
            if r["jobrc"].get(line.n) != line.job_exit:
                problems.append(f"line {line.n}: its job exited {r['jobrc'].get(line.n)}, documented "
                                f"{line.job_exit} "
                                f"{'after Ctrl-C' if line.n in r['interrupted'] else ''}")
    return problems


# --------------------------------------------------------------------------------- the harness

def test_every_block_is_found_and_every_directive_is_known():
    ids = [b.id for b in BLOCKS]
    assert len(ids) == len(set(ids)) and len(BLOCKS) >= 10
    assert {b.doc for b in BLOCKS} == set(DOCS)


def test_a_directive_on_a_blank_or_comment_line_is_refused():
    # hil.md once said 'line 4' for the fifth line (the blank line counts): the emulator it meant to
    # interrupt ran in the foreground until the block's time limit
    for body in ("true\n\nsleep 1", "true\n# a comment\nsleep 1"):
        text = f"<!-- readme-test: line 2: interrupt-after 3: runs until stopped -->\n```sh\n{body}\n```\n"
        with pytest.raises(DirectiveError, match="line 2 of the block is blank or a comment"):
            parse("x.md", text)
    assert parse("x.md", "<!-- readme-test: line 3: exit 0 -->\n```sh\ntrue\n\nsleep 1\n```\n")


def test_the_harness_catches_a_wrong_exit_code_a_missing_file_and_a_job_that_does_not_end(tmp_path):
    text = "\n".join([
        "<!-- readme-test: line 1: writes made.txt -->",
        "<!-- readme-test: line 2: exit 3 -->",
        "<!-- readme-test: line 4: job-ends-within 0.5 -->",
        "```sh",
        "echo hi > made.txt",
        "false              # exits 1, not the documented 3",
        "ls missing-file    # exits 2",
        "sleep 30 &",
        "```",
    ])
    (block,) = parse("x.md", text)
    assert [ln.exit for ln in block.lines] == [0, 3, 0, 0] and block.lines[0].writes == ["made.txt"]
    r = run_block(block, tmp_path, timeout=60)
    assert r["rc"] == {1: 0, 2: 1, 3: 2, 4: 0}
    assert (r["work"] / "made.txt").read_text() == "hi\n"
    assert 4 in r["interrupted"] and r["jobrc"][4] != 0      # Ctrl-C ended it, not itself
    with pytest.raises(DirectiveError, match="needs a reason"):
        parse("x.md", "<!-- readme-test: line 1: skip: -->\n```sh\necho\n```\n")
    with pytest.raises(DirectiveError, match="unknown line directive"):
        parse("x.md", "<!-- readme-test: line 1: exits 2 -->\n```sh\necho\n```\n")


def test_only_a_slow_block_starved_of_its_samples_runs_again(tmp_path):
    flag = tmp_path / "starved-once"
    line = (f"if [ -e {flag} ]; then true; else touch {flag}; "
            f"echo 'final state {STALLED}, 12 active ticks' >&2; exit 3; fi")
    for slow, says, runs, ok in ((True, True, 2, True), (False, True, 1, False), (True, False, 1, False)):
        flag.unlink(missing_ok=True)
        text = line if says else line.replace(STALLED, "FAILSAFE (e-stop)")
        (block,) = parse("x.md", ("<!-- readme-test: slow -->\n" if slow else "") + f"```sh\n{text}\n```\n")
        tmp = tmp_path / f"{slow}-{says}"
        tmp.mkdir()
        r, problems, n = outcome(block, block.lines, tmp)
        assert (n, not problems) == (runs, ok), (slow, says, problems)
