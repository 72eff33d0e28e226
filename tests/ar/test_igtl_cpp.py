"""The headset stream read by the OpenIGTLink C++ library (Debian's ``libopenigtlink-dev``, 1.11).

A small client after the library's own ``Examples/Receiver/ReceiveClient.cxx`` (what many HoloLens
and Unity bridges are built on) is compiled here with g++ against the installed headers.  It connects
to ``study ar-stream --tracker sim`` (the command starts the CAPI tracker simulator itself), reads
every header with the library, unpacks every TRANSFORM and STRING body with the library's CRC64 check
and prints device names, time stamps and matrices.  A pyigtl client reads the same stream in the same
run.  The test checks that the C++ client decoded every message with a valid CRC, that each frame is
the documented device list (``docs/ar-stream.md``, ``study.ar.messages.DEVICE_NAMES``) in order, and
that its matrices equal, value for value, what pyigtl received for the same frame.  Header version 2
(only when asked for) is checked with pyigtl; that the 1.x library cannot read it is shown too.

Skipped, with the reason, where g++ or the library's headers are missing (``.ci/run`` installs
``g++ libopenigtlink-dev``).  Every wait is on frame counts, bounded by time-outs.
"""

from __future__ import annotations

import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyigtl
import pytest

from study.ar.messages import DEVICE_NAMES, PROBE_DEVICE, STATE_DEVICE, parse_state

pytestmark = pytest.mark.timeout(180)

ROOT = Path(__file__).resolve().parents[2]
N_FRAMES = 60  # frames the C++ client reads: 1 s of the 60 Hz simulator

CLIENT_CXX = r"""
// An OpenIGTLink 1.x client after the library's Examples/Receiver/ReceiveClient.cxx: headers and bodies
// are read and unpacked by the library, every body with its CRC64 checked (Unpack(1)).
// Prints one line per message:
//   T <device> <sec> <frac> <version> <m00 m01 m02 m03 m10 ... m23>   (a TRANSFORM, the 3x4 upper part)
//   S <device> <sec> <frac> <version> <encoding> <text>               (a STRING)
//   U '<type>' '<device>' <version> <body size>                       (any other type: skipped)
//   E <what>                                                          (an error; exit code 3)
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include "igtlClientSocket.h"
#include "igtlMessageHeader.h"
#include "igtlStringMessage.h"
#include "igtlTransformMessage.h"

int main(int argc, char** argv) {
  if (argc != 5) {
    std::fprintf(stderr, "usage: %s HOST PORT N_STATE_STRINGS RECEIVE_TIMEOUT_MS\n", argv[0]);
    return 2;
  }
  const int n_wanted = std::atoi(argv[3]);
  igtl::ClientSocket::Pointer socket = igtl::ClientSocket::New();
  if (socket->ConnectToServer(argv[1], std::atoi(argv[2])) != 0) {
    std::printf("E connect\n");
    return 3;
  }
  socket->SetReceiveTimeout(std::atoi(argv[4]));
  igtl::MessageHeader::Pointer header = igtl::MessageHeader::New();
  int n_states = 0;
  while (n_states < n_wanted) {
    header->InitPack();
    int r = socket->Receive(header->GetPackPointer(), header->GetPackSize());
    if (r != header->GetPackSize()) {
      std::printf("E header_receive %d\n", r);
      return 3;
    }
    const unsigned char* raw = static_cast<const unsigned char*>(header->GetPackPointer());
    const int version = (raw[0] << 8) | raw[1];  // before Unpack() converts the byte order in place
    header->Unpack();
    unsigned int sec = 0, frac = 0;
    header->GetTimeStamp(&sec, &frac);
    const char* type = header->GetDeviceType();
    const char* device = header->GetDeviceName();
    if (std::strcmp(type, "TRANSFORM") == 0) {
      igtl::TransformMessage::Pointer msg = igtl::TransformMessage::New();
      msg->SetMessageHeader(header);
      msg->AllocatePack();
      if (socket->Receive(msg->GetPackBodyPointer(), msg->GetPackBodySize()) != msg->GetPackBodySize()) {
        std::printf("E body_receive %s\n", device);
        return 3;
      }
      if (!(msg->Unpack(1) & igtl::MessageHeader::UNPACK_BODY)) {
        std::printf("E crc %s %s\n", type, device);
        return 3;
      }
      igtl::Matrix4x4 m;
      msg->GetMatrix(m);
      std::printf("T %s %u %u %d", device, sec, frac, version);
      for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 4; ++j) std::printf(" %.9g", m[i][j]);
      std::printf("\n");
    } else if (std::strcmp(type, "STRING") == 0) {
      igtl::StringMessage::Pointer msg = igtl::StringMessage::New();
      msg->SetMessageHeader(header);
      msg->AllocatePack();
      if (socket->Receive(msg->GetPackBodyPointer(), msg->GetPackBodySize()) != msg->GetPackBodySize()) {
        std::printf("E body_receive %s\n", device);
        return 3;
      }
      if (!(msg->Unpack(1) & igtl::MessageHeader::UNPACK_BODY)) {
        std::printf("E crc %s %s\n", type, device);
        return 3;
      }
      std::printf("S %s %u %u %d %u %s\n", device, sec, frac, version, msg->GetEncoding(), msg->GetString());
      if (std::strcmp(device, "ArState") == 0) ++n_states;
    } else {
      std::printf("U '%s' '%s' %d %d\n", type, device, version, header->GetBodySizeToRead());
      if (header->GetBodySizeToRead() <= 0) {
        std::printf("E framing: no message type or body size in the header\n");
        return 3;
      }
      socket->Skip(header->GetBodySizeToRead(), 0);
    }
    std::fflush(stdout);
  }
  socket->CloseSocket();
  return 0;
}
"""


def _openigtlink_dirs() -> tuple[Path, Path] | None:
    """(include dir, library dir) from the library's CMake package config, else the Debian layout."""
    configs = [Path("/usr/lib/openigtlink/OpenIGTLinkConfig.cmake")]
    for pattern in ("/usr/lib/*/openigtlink/OpenIGTLinkConfig.cmake", "/usr/local/lib/*/OpenIGTLinkConfig.cmake"):
        configs += sorted(Path("/").glob(pattern.lstrip("/")))
    for cfg in configs:
        if not cfg.is_file():
            continue
        text = cfg.read_text(encoding="utf-8", errors="replace")
        inc = re.search(r'SET\(OpenIGTLink_INCLUDE_DIRS\s+"([^"]+)"', text)
        lib = re.search(r'SET\(OpenIGTLink_LIBRARY_DIRS\s+"([^"]+)"', text)
        if inc and lib:
            include = Path(inc.group(1).split(";")[0])
            if (include / "igtlClientSocket.h").is_file():
                return include, Path(lib.group(1).split(";")[0])
    if Path("/usr/include/openigtlink/igtlClientSocket.h").is_file():
        return Path("/usr/include/openigtlink"), Path("/usr/lib")
    return None


@pytest.fixture(scope="module")
def cpp_client(tmp_path_factory) -> Path:
    cxx = shutil.which("g++")
    if cxx is None:
        pytest.skip("no C++ compiler: install g++ (apt-get install g++) to test against the OpenIGTLink C++ library")
    dirs = _openigtlink_dirs()
    if dirs is None:
        pytest.skip("OpenIGTLink C++ library not installed: apt-get install libopenigtlink-dev")
    include, libdir = dirs
    build = tmp_path_factory.mktemp("igtl_cpp")
    src = build / "receive_client.cxx"
    src.write_text(CLIENT_CXX, encoding="utf-8")
    exe = build / "receive_client"
    cmd = [cxx, "-O1", "-o", str(exe), str(src), f"-I{include}", f"-L{libdir}", f"-Wl,-rpath,{libdir}", "-lOpenIGTLink"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, f"compiling the client against {include} failed:\n{proc.stderr[-3000:]}"
    return exe


class ArStreamCommand:
    """``study ar-stream --tracker sim`` in its own process; :attr:`port` once it streams."""

    def __init__(self, *args: str) -> None:
        cmd = [sys.executable, "-m", "study", "ar-stream", "--tracker", "sim", "--rate-hz", "60"]
        cmd += ["--port", "0", "--duration", "120", *args]
        env = {
            **os.environ,
            "PYTHONUNBUFFERED": "1",
            "PYTHONFAULTHANDLER": "1",  # a hung stream's threads are dumped to stderr on SIGABRT (stop())
            "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
        }
        # stderr into a file, not a pipe nobody reads while it streams: a full pipe (64 KiB of warnings)
        # would block the stream's logging, then the stream, and its exit
        self.err = tempfile.TemporaryFile(mode="w+", encoding="utf-8")
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self.err, text=True, env=env)
        self.lines: queue.Queue[str] = queue.Queue()
        self.out: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()
        self.port = self._wait_for_port(timeout_s=60.0)

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line)

    def _wait_for_port(self, timeout_s: float) -> int:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            try:
                line = self.lines.get(timeout=max(0.01, end - time.monotonic()))
            except queue.Empty:
                break
            self.out.append(line)
            m = re.search(r"to OpenIGTLink 127\.0\.0\.1:(\d+)", line)
            if m:
                return int(m.group(1))
        self.stop()
        raise AssertionError(f"ar-stream did not start streaming: {''.join(self.out)}")

    def stop(self) -> tuple[int, str]:
        """Ctrl-C, as an operator stops it; (exit code, stderr)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:  # a bound for a hung process, not a speed requirement: a loaded 2-core machine is slow to stop
            self.proc.wait(timeout=120)
        except subprocess.TimeoutExpired:  # hung: SIGABRT makes the fault handler print every thread's stack
            self.proc.send_signal(signal.SIGABRT)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.err.seek(0)
        err = self.err.read()
        self.err.close()
        return self.proc.returncode, err


class PyigtlFrames:
    """A pyigtl client grouping what arrives into frames by time stamp (every message of a frame has the
    frame's time stamp); a frame is complete once its ``ArState`` arrived with all its transforms."""

    def __init__(self, port: int) -> None:
        self.client = pyigtl.OpenIGTLinkClient("127.0.0.1", port)
        self._by_stamp: dict[float, dict[str, pyigtl.MessageBase]] = defaultdict(dict)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            messages = self.client.get_latest_messages()
            with self._lock:
                for m in messages:
                    self._by_stamp[m.timestamp][m.device_name] = m
            time.sleep(0.002)

    def frames(self) -> dict[int, dict[str, pyigtl.MessageBase]]:
        """Complete frames by tracker frame number."""
        out = {}
        with self._lock:
            groups = [dict(g) for g in self._by_stamp.values()]
        for g in groups:
            if STATE_DEVICE in g and set(g) == set(_expected_devices(g[STATE_DEVICE].string)):
                out[int(parse_state(g[STATE_DEVICE].string)["frame"])] = g
        return out

    def wait_for(self, n: int, timeout_s: float = 60.0) -> bool:
        end = time.monotonic() + timeout_s
        while len(self.frames()) < n:
            if time.monotonic() > end:
                return False
            time.sleep(0.02)
        return True

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.client.stop()


def _expected_devices(state_text: str) -> list[str]:
    """The documented message list of a frame, in order: ``ProbeTip`` only while the probe is visible."""
    missing = parse_state(state_text)["status"] == "probe_missing"
    return [d for d in DEVICE_NAMES if not (missing and d == PROBE_DEVICE)]


def run_cpp_client(exe: Path, port: int, n_frames: int = N_FRAMES) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(exe), "127.0.0.1", str(port), str(n_frames), "10000"], capture_output=True, text=True, timeout=120
    )


def parse_cpp_output(stdout: str) -> list[list[tuple]]:
    """The C++ client's lines as frames: the messages up to and including each ``ArState`` STRING."""
    frames, current = [], []
    for line in stdout.splitlines():
        kind, rest = line.split(" ", 1)
        if kind == "T":
            device, sec, frac, version, *values = rest.split()
            M = np.eye(4)
            M[:3, :] = np.array([float(v) for v in values]).reshape(3, 4)
            current.append(("TRANSFORM", device, (int(sec), int(frac)), int(version), M))
        elif kind == "S":
            device, sec, frac, version, encoding, text = rest.split(" ", 5)
            current.append(("STRING", device, (int(sec), int(frac)), int(version), (int(encoding), text)))
            if device == STATE_DEVICE:
                frames.append(current)
                current = []
        else:
            raise AssertionError(f"the C++ client could not decode the stream: {line}")
    return frames


@pytest.mark.parametrize("units", [None, "mm"])
def test_the_cpp_library_decodes_the_default_stream(cpp_client, units):
    stream = ArStreamCommand(*(["--units", units] if units else []))
    pyigtl_frames = PyigtlFrames(stream.port)
    try:
        assert pyigtl_frames.wait_for(1), "pyigtl received no complete frame"
        run = run_cpp_client(cpp_client, stream.port)
        assert pyigtl_frames.wait_for(10), "pyigtl received fewer than 10 complete frames"
        theirs = pyigtl_frames.frames()
    finally:
        pyigtl_frames.stop()
        code, err = stream.stop()
    assert run.returncode == 0, f"C++ client failed (exit {run.returncode}): {run.stdout[-2000:]} {run.stderr[-2000:]}"
    assert code == 0, err[-8000:]  # a hung stream's thread dump is at the end
    assert "header version 1" in "".join(stream.out)

    frames = parse_cpp_output(run.stdout)
    assert len(frames) == N_FRAMES  # every message of every frame decoded, each body's CRC64 checked
    numbers = []
    for frame in frames:
        state_text = frame[-1][4][1]
        state = parse_state(state_text)
        assert state["units"] == (units or "m")
        assert [m[1] for m in frame] == _expected_devices(state_text)  # the documented names, in order
        assert [m[0] for m in frame] == ["TRANSFORM"] * (len(frame) - 1) + ["STRING"]
        assert all(m[3] == 1 for m in frame)  # header version 1
        assert len({m[2] for m in frame}) == 1  # one time stamp per frame
        assert frame[-1][4][0] == 3  # US-ASCII
        for m in frame[:-1]:  # rigid transforms
            R = m[4][:3, :3]
            np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-5)
        numbers.append(int(state["frame"]))
    assert numbers == sorted(set(numbers))  # in order, each frame once

    # the same frames as pyigtl received them in this run: the same float32 values
    common = sorted(set(numbers) & set(theirs))
    assert len(common) >= 5, f"pyigtl and the C++ client share only {len(common)} frames"
    by_number = dict(zip(numbers, frames))
    for k in common:
        for kind, device, _, _, value in by_number[k]:
            if kind == "TRANSFORM":
                # %.9g round-trips a float32: compare as float32, bit for bit
                mine = value.astype(np.float32)
                np.testing.assert_array_equal(mine, np.asarray(theirs[k][device].matrix, dtype=np.float32))
            else:
                assert value[1] == theirs[k][device].string


def test_version_2_for_pyigtl_and_not_for_the_cpp_library(cpp_client):
    """``--header-version 2``: pyigtl reads the extended header (message id = frame number) and the
    metadata; the 1.x C++ library finds no message type in it, which is why 1 is the default."""
    stream = ArStreamCommand("--header-version", "2")
    pyigtl_frames = PyigtlFrames(stream.port)
    try:
        assert pyigtl_frames.wait_for(5), "pyigtl received fewer than 5 complete frames"
        theirs = pyigtl_frames.frames()
        run = run_cpp_client(cpp_client, stream.port, n_frames=1)
    finally:
        pyigtl_frames.stop()
        code, err = stream.stop()
    assert code == 0, err[-8000:]  # a hung stream's thread dump is at the end
    assert "header version 2" in "".join(stream.out)
    for number, msgs in theirs.items():
        for m in msgs.values():
            assert m.header_version == 2 and m.message_id == number
            assert m.metadata == {"units": "m", "frame": str(number)}
    assert run.returncode == 3 and "E framing" in run.stdout, run.stdout[-2000:]
    assert run.stdout.startswith("U '' ''")  # no type, no device name: the 1.x header parser cannot read v2


def test_header_version_and_units_flags(capsys):
    from study.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["ar-stream", "--tracker", "sim", "--header-version", "3"])
    assert exc.value.code == 2
    assert "--header-version: invalid choice: 3 (choose from 1, 2)" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["ar-stream", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "3D Slicer and PLUS use millimetres, so give mm for them" in text
    assert "default: the protocol's [headset] header_version, 1" in text
