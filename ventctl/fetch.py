"""Downloading the real RespiraWorks recordings from their pinned public commit.

The files land in ``<dest>/respiraworks/<folder>/<file>`` (the layout of ``../shared/data``), so
``--data-dir <dest>`` or ``VENTCTL_DATA=<dest>`` finds them afterwards.
"""

from __future__ import annotations

import os
import shutil
import socket
import tempfile
import urllib.error
import urllib.parse
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from ventctl.datapaths import DATA_ENV, PROJECT_ROOT
from ventctl.errors import FetchError  # noqa: F401  (re-exported: ventctl.fetch.FetchError)

#: the RespiraWorks/Ventilator commit the data are pinned to (parent of the one removing them)
RESPIRAWORKS_COMMIT = "718bce04b057355dfa2d07d054d4cf412ec41643"
#: raw-file URL of ``software/sample-data`` at that commit; a file is ``<base>/<upstream folder>/<file>``
RESPIRAWORKS_BASE_URL = ("https://raw.githubusercontent.com/RespiraWorks/Ventilator/"
                         f"{RESPIRAWORKS_COMMIT}/software/sample-data")
_PC = tuple(f"covent_pc_{n}.dat" for n in range(1, 9))
_0617_PREFIX = "20200617-NewPinchValve-QuickLung-Baseline-Master-e0e7ec2"
#: local folder name -> (upstream folder path under sample-data, file names)
RESPIRAWORKS_FILES = {
    "2020-07-31-UFlow-Performance": ("2020-07-31-UFlow-Performance", _PC),
    "2020-06-21-RunForRecord2-AIR": ("2020-06-21-RunForRecord2-AIR-and-OXY/20200621-RunForRecord2-AIR", _PC),
    "2020-07-01-Control-Tests-AIR": ("2020-07-01-Control-Tests-AIR-and-OXY/2020-07-01-Control-Tests-AIR", _PC),
    "2020-06-17-covent-tests-QuickLung": ("2020-06-17-covent-tests-QuickLung", tuple(_0617_PREFIX + f for f in _PC)),
}
#: seconds to wait for each request
DEFAULT_TIMEOUT = 30.0




@dataclass(frozen=True)
class FetchedFile:
    url: str
    path: Path
    n_bytes: int


@dataclass
class FetchResult:
    """What a fetch wrote: the data directory and every file (URL, local path, size in bytes)."""

    dest: Path
    files: list = field(default_factory=list)

    @property
    def n_bytes(self) -> int:
        return sum(f.n_bytes for f in self.files)


def default_dest() -> Path:
    """Where fetched data go by default: ``$VENTCTL_DATA``, else ``../shared/data`` beside the project."""
    env = os.environ.get(DATA_ENV)
    return Path(env) if env else PROJECT_ROOT.parent / "shared" / "data"


def _download(url: str, timeout: float) -> bytes:
    try:
        with urllib.request.urlopen(url, timeout=timeout) as resp:
            return resp.read()
    except urllib.error.HTTPError as e:
        raise FetchError(f"cannot download {url}: HTTP {e.code} {e.reason}; check --base-url") from None
    except (urllib.error.URLError, socket.timeout, TimeoutError, ConnectionError) as e:
        reason = getattr(e, "reason", e)
        raise FetchError(f"cannot download {url}: {reason} (offline or unreachable?); retry when online or "
                         f"pass --base-url URL of a mirror") from None
    except ValueError as e:  # a malformed URL
        raise FetchError(f"cannot download {url}: {e}; --base-url must be an http(s) URL") from None


def fetch_respiraworks(dest: str | os.PathLike | None = None, base_url: str = RESPIRAWORKS_BASE_URL,
                       timeout: float = DEFAULT_TIMEOUT,
                       progress: Callable[[FetchedFile], None] | None = None) -> FetchResult:
    """Download the four RespiraWorks folders' ``.dat`` files into ``<dest>/respiraworks/``.

    Each file is downloaded, written to a temporary file in the destination's file system, checked
    to parse with :func:`ventctl.io.read_replay`, then moved into place with :func:`os.replace`
    (never a half-written or unreadable file under its real name). ``progress`` is called after each.

    Raises
    ------
    FetchError
        Offline or unreachable server, HTTP error, a destination that cannot be written, or a file
        that does not parse (the message names the URL).
    """
    from ventctl.io import read_replay  # late: ventctl.io is heavier than this module needs
    from ventctl.errors import InputFileError

    root = Path(dest) if dest is not None else default_dest()
    out = root / "respiraworks"
    result = FetchResult(dest=root)
    base = base_url.rstrip("/")
    created = [d for d in (root, out) if not d.exists()]
    try:
        out.mkdir(parents=True, exist_ok=True)
        tmpdir = Path(tempfile.mkdtemp(prefix=".fetch-", dir=out))
    except OSError as e:
        raise FetchError(f"cannot write into {out}: {e.strerror}; pass --dest DIR") from None
    try:
        for local, (upstream, names) in RESPIRAWORKS_FILES.items():
            for name in names:
                url = f"{base}/{urllib.parse.quote(upstream)}/{urllib.parse.quote(name)}"
                body = _download(url, timeout)
                (tmpdir / local).mkdir(exist_ok=True)
                tmp = tmpdir / local / name
                final = out / local / name
                try:
                    tmp.write_bytes(body)
                    read_replay(tmp)
                except InputFileError as e:
                    why = str(e).replace(e.path, name)  # the temporary path means nothing to the user
                    raise FetchError(f"downloaded {url} does not parse: {why}") from None
                try:
                    final.parent.mkdir(exist_ok=True)
                    os.replace(tmp, final)
                except OSError as e:
                    raise FetchError(f"cannot write {final}: {e.strerror}; pass --dest DIR") from None
                f = FetchedFile(url=url, path=final, n_bytes=len(body))
                result.files.append(f)
                if progress is not None:
                    progress(f)
    finally:
        shutil.rmtree(tmpdir, ignore_errors=True)
        if not result.files:  # nothing fetched: leave no empty directories behind
            for d in reversed(created):
                try:
                    d.rmdir()
                except OSError:
                    pass
    return result
