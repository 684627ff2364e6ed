"""The MCU side in C, built on the host with gcc -Wall -Wextra -Werror and run against the shared
vectors and MCU scenarios; and the C stream decoder compared with the Python one on random and
mutated streams."""

from __future__ import annotations

import random
import shutil
import subprocess
from pathlib import Path

import pytest

from firmware_bridge import codec

FW = Path(__file__).resolve().parents[1] / "firmware_bridge" / "firmware"

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None or shutil.which("make") is None,
                                reason="gcc and make are needed to build the firmware tests "
                                       "(Debian: apt-get install gcc make)")


def make(*targets, build: Path, timeout=300):
    return subprocess.run(["make", "-s", "-C", str(FW), f"BUILD={build}", *targets],
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def build(tmp_path_factory):
    b = tmp_path_factory.mktemp("fw")
    r = make("test", build=b)
    assert r.returncode == 0, r.stdout + r.stderr
    return b, r.stdout


def test_c_build_is_warning_free_and_passes_the_vectors(build):
    _, out = build
    assert "vectors:" in out and ", 0 failed" in out.split("vectors:")[1].splitlines()[0]
    n = int(out.split("vectors: ")[1].split(" passed")[0])
    assert n > 100


def test_c_mcu_follows_the_shared_scenarios(build):
    _, out = build
    line = out.split("mcu scenarios: ")[1].splitlines()[0]
    assert line.endswith(", 0 failed") and int(line.split(" passed")[0]) > 1000


def test_c_under_address_and_undefined_behaviour_sanitizers(tmp_path):
    r = make("asan", build=tmp_path)
    if r.returncode != 0 and ("asan" in r.stderr.lower() and "cannot find" in r.stderr.lower()):
        pytest.skip("the sanitizer runtime is not installed (Debian: libasan8, libubsan1)")
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.count(", 0 failed") == 2


def test_board_layer_compiles_warning_free(tmp_path):
    r = make("board-check", build=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.mark.skipif(shutil.which("arm-none-eabi-gcc") is None,
                    reason="arm-none-eabi-gcc not installed (Debian: gcc-arm-none-eabi); the "
                           "Nucleo-F446RE image is not built")
def test_nucleo_image_links(tmp_path):
    r = make("firmware", build=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert (tmp_path / "arm" / "tdfh-f446re.bin").stat().st_size > 1000


def python_decode(data: bytes) -> str:
    """The Python decoder's report in the C test program's format (payloads re-packed from their fields,
    so reserved bytes read as zero on both sides)."""
    out = []
    d = codec.Decoder({t: (lambda p: out.append(codec.payload_of(codec.fields(p)).hex())) for t in codec.PAYLOAD_LEN})
    d.feed(data)
    return " ".join([f"{d.frames} {d.bad} {d.discarded} {d.salvaged}", *out])


def test_c_and_python_stream_decoders_agree(build):
    b, _ = build
    rng = random.Random(7)
    streams = []
    for i in range(1500):
        frames = []
        for _ in range(rng.randrange(1, 8)):
            t = rng.choice(sorted(codec.PAYLOAD_LEN))
            body = bytes([t]) + bytes(rng.randrange(256) for _ in range(codec.PAYLOAD_LEN[t] - 1))
            frames.append(bytes(codec.frame(body)))
        s = bytearray(b"".join(frames))
        for _ in range(rng.randrange(0, 5)):
            op = rng.randrange(4)
            j = rng.randrange(len(s)) if s else 0
            if op == 0 and s:
                s[j] ^= 1 << rng.randrange(8)
            elif op == 1:
                s[j:j] = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 30)))
            elif op == 2 and s:
                del s[j:j + rng.randrange(1, 10)]
            elif s:
                s[j] = 0
        if i % 10 == 0:
            s = bytearray(rng.randrange(256) for _ in range(rng.randrange(0, 200)))
        streams.append(bytes(s))
    r = subprocess.run([str(b / "decode_stream")], input="\n".join(x.hex() for x in streams) + "\n",
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert len(lines) == len(streams)
    for s, line in zip(streams, lines):
        assert line == python_decode(s), s.hex()
