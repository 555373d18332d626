"""Atomic file writes: nothing on disk is ever half-written.

`atomic_write(path, write)` calls `write(f)` on a binary file object opened on a temporary name in
the destination directory, flushes and fsyncs it, then renames it over `path` (os.replace is atomic
on POSIX). On any error, including KeyboardInterrupt, the temporary file is removed and `path` keeps
its previous content. (envs/ has its own copy in envs/demos.py: envs imports nothing from here.)
"""
from __future__ import annotations

import os
import pathlib
import secrets
from typing import BinaryIO, Callable


def atomic_write(path: str | os.PathLike, write: Callable[[BinaryIO], object]) -> pathlib.Path:
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
  fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)  # mode as the umask allows
  try:
    with os.fdopen(fd, "wb") as f:
      write(f)
      f.flush()
      os.fsync(f.fileno())
    os.replace(tmp, path)
  except BaseException:
    tmp.unlink(missing_ok=True)
    raise
  return path


def atomic_write_text(path: str | os.PathLike, text: str) -> pathlib.Path:
  return atomic_write(path, lambda f: f.write(text.encode()))
