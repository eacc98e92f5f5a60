"""A filesystem of its own that can be filled and freed, mounted on a folder (root, or a mount namespace that allows
it), for the disk-full fault and its regression tests: a tmpfs, or an ext4 image file on a loop device.

A tmpfs holds what is written in memory, so it suits a few megabytes (the tests); the fault benchmark's data folders
hold checkpoints of a hundred megabytes each, round after round, so they lie on sparse images, which take only what
is written, on the disk that holds them. ``fill`` allocates filler files over the free space but ``leave_bytes``
(allocated, never written: instant, and on an image no real disk is spent), so the next writes run out of space as
on a full disk; ``free`` removes them.
"""

from __future__ import annotations

import errno
import os
import subprocess
from dataclasses import dataclass
from pathlib import Path

FILLER = ".disk-filler"
_SLACK = 64 * 1024  # a fill stops this close to full


class DiskUnavailable(RuntimeError):
    """No filesystem can be mounted here (not root, no mount permission, no loop device); the reason is the message."""


def _run(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(list(argv), capture_output=True, text=True)


@dataclass
class SmallDisk:
    """A filesystem of ``size_bytes`` on ``path`` (created when missing), once ``mount`` returned: a tmpfs, or with
    ``image`` an ext4 filesystem in that (sparse) file."""

    path: Path
    size_bytes: int
    image: Path | None = None

    def mount(self) -> SmallDisk:
        if os.geteuid() != 0:
            raise DiskUnavailable("mounting a filesystem needs root")
        self.path.mkdir(parents=True, exist_ok=True)
        if self.image is None:
            done = _run("mount", "-t", "tmpfs", "-o", f"size={self.size_bytes},mode=0755", "tmpfs", str(self.path))
        else:
            with self.image.open("wb") as out:
                out.truncate(self.size_bytes)
            # No journal: a throw-away filesystem, and nothing written before the service writes.
            made = _run("mkfs.ext4", "-q", "-F", "-m", "0", "-O", "^has_journal", str(self.image))
            if made.returncode != 0:
                self.image.unlink()
                raise DiskUnavailable(f"mkfs.ext4 failed: {made.stderr.strip() or made.returncode}")
            done = _run("mount", "-o", "loop", str(self.image), str(self.path))
        if done.returncode != 0:
            if self.image is not None:
                self.image.unlink()
            raise DiskUnavailable(f"mount failed: {done.stderr.strip() or done.returncode}")
        if (self.path / "lost+found").is_dir():
            (self.path / "lost+found").rmdir()  # the folder as the service made it: empty
        return self

    def unmount(self) -> None:
        if _run("umount", str(self.path)).returncode != 0:  # a process still holds a file there: detach it now
            _run("umount", "-l", str(self.path))
        if self.image is not None:
            self.image.unlink(missing_ok=True)

    def free_bytes(self) -> int:
        stat = os.statvfs(self.path)
        return stat.f_bavail * stat.f_frsize

    def fill(self, leave_bytes: int = 0) -> None:
        """Leave at most about ``leave_bytes`` free (and at least that, but for a filesystem's own bookkeeping)."""
        for n in range(64):
            size = self.free_bytes() - leave_bytes
            if size < _SLACK:
                return
            fd = os.open(self.path / f"{FILLER}-{n}", os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            try:
                # A little short: the file's own extents take blocks too (the next filler takes what is left).
                os.posix_fallocate(fd, 0, max(size - size // 64, _SLACK))
            except OSError as exc:
                if exc.errno != errno.ENOSPC:
                    raise
            finally:
                os.close(fd)
        raise RuntimeError(f"could not fill {self.path}: something keeps freeing space")

    def free(self) -> None:
        for filler in self.path.glob(f"{FILLER}-*"):
            filler.unlink()

    def __enter__(self) -> SmallDisk:
        return self.mount()

    def __exit__(self, *exc: object) -> None:
        self.unmount()
