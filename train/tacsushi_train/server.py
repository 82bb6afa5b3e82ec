"""`tacsushi-server` as a child process on a loopback port the OS picks."""

from __future__ import annotations

import atexit
import re
import subprocess
import threading
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


class Server:
    """`tacsushi-server` on a package, on a loopback port the OS picks."""

    def __init__(self, binary: Path, package: Path, extra_args: tuple[str, ...] = ("--workers", "1")):
        if not binary.is_file():
            raise SystemExit(f"--server-bin {binary}: no such file (cargo build --release -p tacsushi-server)")
        self.log_lines: list[str] = []
        self.proc = subprocess.Popen(
            [str(binary.resolve()), "--listen", "127.0.0.1:0", "--model-dir", str(Path(package).resolve()), *extra_args],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=REPO,
        )
        atexit.register(self.stop)
        self.addr: str | None = None
        ready = threading.Event()

        def read():
            assert self.proc.stderr is not None
            for line in self.proc.stderr:
                line = re.sub(r"\x1b\[[0-9;]*m", "", line)
                self.log_lines.append(line)
                m = re.search(r"addr=(\S+)", line)
                if m and "listening" in line and self.addr is None:
                    self.addr = m.group(1)
                if "model warm; serving" in line:
                    ready.set()
            ready.set()

        threading.Thread(target=read, daemon=True).start()
        if not ready.wait(120) or self.addr is None or self.proc.poll() is not None:
            self.stop()
            raise SystemExit(f"{binary} --model-dir {package} did not start:\n" + "".join(self.log_lines[-20:]))

    def stop(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()

    @property
    def url(self) -> str:
        return f"http://{self.addr}"
