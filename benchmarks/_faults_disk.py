"""A small filesystem that can be filled and freed: a tmpfs mounted on a folder (root, or a mount namespace that
allows it), for the disk-full fault and its regression tests.

``fill`` shrinks the tmpfs to what it holds plus ``leave_bytes``, so the next writes run out of space exactly as on
a full disk, without spending memory on a filler file; ``free`` grows it back to its size.
"""

from __future__ import annotations

import os
import subprocess
from dataclasses import dataclass
from pathlib import Path

_PAGE = os.sysconf("SC_PAGE_SIZE")


class DiskUnavailable(RuntimeError):
    """No small filesystem can be mounted here (not root, no mount permission); the reason is the message."""


@dataclass
class SmallDisk:
    """A tmpfs of ``size_bytes`` on ``path`` (created when missing), once ``mount`` returned."""

    path: Path
    size_bytes: int
    full: bool = False

    def _mount(self, *options: str) -> subprocess.CompletedProcess[str]:
        argv = ["mount", "-t", "tmpfs", "-o", ",".join(options), "tmpfs", str(self.path)]
        return subprocess.run(argv, capture_output=True, text=True)

    def mount(self) -> SmallDisk:
        if os.geteuid() != 0:
            raise DiskUnavailable("mounting a tmpfs needs root")
        self.path.mkdir(parents=True, exist_ok=True)
        done = self._mount(f"size={self.size_bytes}", "mode=0755")
        if done.returncode != 0:
            raise DiskUnavailable(f"mount -t tmpfs failed: {done.stderr.strip() or done.returncode}")
        return self

    def unmount(self) -> None:
        done = subprocess.run(["umount", str(self.path)], capture_output=True, text=True)
        if done.returncode != 0:  # a process still holds a file there: detach it now, it goes when they close
            subprocess.run(["umount", "-l", str(self.path)], capture_output=True, text=True)

    def used_bytes(self) -> int:
        stat = os.statvfs(self.path)
        return (stat.f_blocks - stat.f_bfree) * stat.f_frsize

    def free_bytes(self) -> int:
        stat = os.statvfs(self.path)
        return stat.f_bavail * stat.f_frsize

    def fill(self, leave_bytes: int = 0) -> None:
        """Leave at most ``leave_bytes`` (rounded up to a page) free. Retried while writers race the resize."""
        for _ in range(20):
            size = -(-(self.used_bytes() + leave_bytes) // _PAGE) * _PAGE
            if self._resize(max(size, _PAGE)):
                self.full = True
                return
        raise RuntimeError(f"could not fill {self.path}: it kept growing under the resize")

    def free(self) -> None:
        if not self._resize(self.size_bytes):
            raise RuntimeError(f"could not give {self.path} its {self.size_bytes} bytes back")
        self.full = False

    def _resize(self, size: int) -> bool:
        return self._mount("remount", f"size={size}").returncode == 0

    def __enter__(self) -> SmallDisk:
        return self.mount()

    def __exit__(self, *exc: object) -> None:
        self.unmount()
