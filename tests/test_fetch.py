"""``ventctl data fetch respiraworks`` against a local HTTP server on 127.0.0.1 (no outside network),
``ventctl data list``, and the failures: unreachable server, HTTP 404, a file that does not parse."""

import functools
import http.server
import json
import socket
import threading
from pathlib import Path

import pytest

from ventctl.fetch import RESPIRAWORKS_BASE_URL, RESPIRAWORKS_COMMIT, RESPIRAWORKS_FILES

from _cli import run

SAMPLE = "software/sample-data"


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass


@pytest.fixture
def serve():
    """Start a server on 127.0.0.1 for a directory; yields a function dir -> base URL."""
    servers = []

    def start(root: Path) -> str:
        handler = functools.partial(_Quiet, directory=str(root))
        srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
        threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()
        servers.append(srv)
        return f"http://127.0.0.1:{srv.server_address[1]}/{SAMPLE}"

    yield start
    for srv in servers:
        srv.shutdown()
        srv.server_close()


def upstream_tree(respiraworks: Path, root: Path) -> Path:
    """The upstream layout (``software/sample-data/<upstream folder>/<file>``) as symlinks to the
    local data, built in ``root``."""
    for local, (upstream, names) in RESPIRAWORKS_FILES.items():
        d = root / SAMPLE / upstream
        d.mkdir(parents=True)
        for n in names:
            (d / n).symlink_to(respiraworks / local / n)
    return root


def test_pinned_url_is_the_data_readme_pattern():
    assert RESPIRAWORKS_BASE_URL == ("https://raw.githubusercontent.com/RespiraWorks/Ventilator/"
                                     "718bce04b057355dfa2d07d054d4cf412ec41643/software/sample-data")
    assert RESPIRAWORKS_COMMIT in RESPIRAWORKS_BASE_URL
    assert sum(len(names) for _, names in RESPIRAWORKS_FILES.values()) == 32


def test_file_list_matches_the_shared_data(respiraworks):
    for local, (_, names) in RESPIRAWORKS_FILES.items():
        assert sorted(names) == sorted(p.name for p in (respiraworks / local).glob("*.dat")), local


def test_fetch_from_local_server_then_list(respiraworks, tmp_path, serve, capsys):
    base = serve(upstream_tree(respiraworks, tmp_path / "srv"))
    dest = tmp_path / "dest"
    code, out, err = run(capsys, "data", "fetch", "respiraworks", "--dest", str(dest), "--base-url", base)
    assert code == 0, err
    assert err == ""
    total = 0
    for local, (_, names) in RESPIRAWORKS_FILES.items():
        for n in names:
            got, want = dest / "respiraworks" / local / n, respiraworks / local / n
            assert got.read_bytes() == want.read_bytes()
            total += want.stat().st_size
    assert f"fetched 32 RespiraWorks files ({total} bytes)" in out
    assert [p.name for p in (dest / "respiraworks").iterdir() if p.name.startswith(".")] == []  # no temp dir left

    code, out, _ = run(capsys, "data", "list", "--data-dir", str(dest), "--json")
    d = json.loads(out)
    assert code == 0 and len(d["files"]) == 32
    assert all(f["R"] is not None and f["C"] is not None for f in d["files"])


def test_unreachable_server_exits_2_with_one_line(tmp_path, capsys):
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    dest = tmp_path / "dest"
    code, out, err = run(capsys, "data", "fetch", "respiraworks", "--dest", str(dest),
                         "--base-url", f"http://127.0.0.1:{port}", "--timeout", "5")
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and "Traceback" not in err
    assert f"cannot download http://127.0.0.1:{port}/" in err and "offline or unreachable" in err
    assert not dest.exists()  # nothing written


def test_missing_files_on_server_exit_2(tmp_path, serve, capsys):
    (tmp_path / "empty").mkdir()
    base = serve(tmp_path / "empty")
    code, _, err = run(capsys, "data", "fetch", "respiraworks", "--dest", str(tmp_path / "d"), "--base-url", base)
    assert code == 2 and err.count("\n") == 1 and "HTTP 404" in err


def test_file_that_does_not_parse_is_not_kept(respiraworks, tmp_path, serve, capsys):
    root = upstream_tree(respiraworks, tmp_path / "srv")
    upstream, names = RESPIRAWORKS_FILES["2020-07-31-UFlow-Performance"]
    bad = root / SAMPLE / upstream / names[2]
    bad.unlink()
    bad.write_text("<html>rate limited</html>\n")
    base = serve(root)
    dest = tmp_path / "dest"
    code, _, err = run(capsys, "data", "fetch", "respiraworks", "--dest", str(dest), "--base-url", base)
    assert code == 2 and err.count("\n") == 1
    assert f"{names[2]} does not parse: {names[2]}:1: unknown .dat column set" in err, err
    kept = dest / "respiraworks" / "2020-07-31-UFlow-Performance"
    assert sorted(p.name for p in kept.iterdir()) == sorted(names[:2])  # the good ones before it, not the bad one


def test_list_without_data_exits_2_and_says_how_to_get_it(tmp_path, capsys):
    code, out, err = run(capsys, "data", "list", "--data-dir", str(tmp_path / "nowhere"))
    assert code == 2 and out == "" and err.count("\n") == 1
    assert "ventctl data fetch respiraworks" in err
