"""pytest plugin: a project's controller designs (YAML specs) as tests.

Registered through the ``pytest11`` entry point, so it loads wherever ventctl is installed, and stays
inert until a project opts in, by an ini option::

    [pytest]
    ventctl_designs = designs/*.yaml

(glob patterns relative to the ini file's directory) or by naming its specs ``*.design.yaml``.
Each design becomes one item ``<spec>::evaluate`` (the evaluation runs and its closed loop is
stable) and one item per requirement of the spec, named like the requirement (``<spec>::max_overshoot_pct``),
so ``pytest -k max_overshoot`` and ``pytest designs/default.yaml`` select as usual. A design is
evaluated once per session (:class:`DesignCache`) and shared by its items; a design that tunes by
search (``controller.tuning.method`` grid or search) is marked ``slow``.

``--ventctl-report DIR`` writes each design's report (``report.html``, ``results.json``, figures)
into ``DIR/<spec path without .yaml>/``; failure messages say where. Under pytest-xdist the items of a
design carry ``xdist_group`` marks, and with ``ventctl_designs`` set a plain ``-n N`` distributes by
group (``--dist loadgroup``) so that each design is still evaluated once.

The fixtures ``ventctl_design``, ``ventctl_replay`` and ``ventctl_lung`` serve hand-written tests
(docs/pytest.md). This module imports nothing heavy at load time: it is imported by every pytest run
in an environment with ventctl installed.
"""

from __future__ import annotations

import glob
import os
import time
from pathlib import Path

import pytest

#: ini option naming the design specs (glob patterns, relative to the ini file's directory)
INI_DESIGNS = "ventctl_designs"
#: file-name endings that make a spec a design test without the ini option
DESIGN_SUFFIXES = (".design.yaml", ".design.yml")
#: tuning methods that search (many closed-loop simulations): their designs are marked slow
SEARCH_METHODS = ("grid", "search")
#: name of the design's own item
EVALUATE_ITEM = "evaluate"
#: user property of a test that ran a design's evaluation: (spec path, seconds taken)
EVALUATED_PROPERTY = "ventctl_evaluated"

_CACHE = pytest.StashKey["DesignCache"]()
_GLOBBED = pytest.StashKey[frozenset]()
#: workerinput key: the xdist controller distributes by group
_LOADGROUP = "ventctl_loadgroup"


# ------------------------------------------------------------------------------------ options
def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("ventctl", "ventctl design specs")
    group.addoption("--ventctl-report", dest="ventctl_report", metavar="DIR", default=None,
                    help="Write each design's report.html, results.json and figures into DIR/<spec>/.")
    parser.addini(INI_DESIGNS, type="args", default=[],
                  help="Glob patterns (relative to the ini file) of ventctl design specs to collect as tests, "
                       "e.g. designs/*.yaml. Files named *.design.yaml are collected without it.")


def _report_root(config: pytest.Config) -> Path | None:
    opt = config.getoption("ventctl_report", None)
    if not opt:
        return None
    d = Path(opt)
    return d if d.is_absolute() else Path(config.invocation_params.dir) / d


def _explicit_dist(config: pytest.Config) -> bool:
    args = list(config.invocation_params.args) + os.environ.get("PYTEST_ADDOPTS", "").split()
    return any(a == "--dist" or a.startswith("--dist=") or a == "-d" for a in args)


@pytest.hookimpl(tryfirst=True)
def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "slow: a ventctl design that tunes its controller by search "
                                       "(deselect with -m 'not slow')")
    d = _report_root(config)
    if d is not None:
        if d.exists() and not d.is_dir():
            raise pytest.UsageError(f"--ventctl-report {d}: exists and is not a directory; give a directory to write "
                                    "the design reports into")
        try:
            d.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise pytest.UsageError(f"--ventctl-report {d}: cannot create the directory ({e.strerror}); give a "
                                    "writable directory") from None
        if not os.access(d, os.W_OK):
            raise pytest.UsageError(f"--ventctl-report {d}: the directory is not writable; give a writable directory")
    config.stash[_CACHE] = DesignCache(d, config.rootpath)
    config.pluginmanager.register(_Summary(config), "ventctl-summary")
    # pytest-xdist: keep each design's items on one worker (one evaluation per design) unless the
    # user chose a distribution mode. The controller schedules by group; its workers re-parse the
    # command line, so they learn it from their workerinput (pytest_configure_node)
    if hasattr(config, "workerinput"):
        if config.workerinput.get(_LOADGROUP):
            config.option.loadgroup = True
    elif (config.getini(INI_DESIGNS) and getattr(config.option, "dist", "no") == "load"
            and not _explicit_dist(config) and config.pluginmanager.hasplugin("xdist")):
        config.option.dist = "loadgroup"


@pytest.hookimpl(optionalhook=True)
def pytest_configure_node(node) -> None:
    """pytest-xdist (controller): tell a worker that the run distributes by group."""
    node.workerinput[_LOADGROUP] = node.config.getoption("dist", "no") == "loadgroup"


# ------------------------------------------------------------------------------------ collection
def _designs_by_ini(config: pytest.Config) -> frozenset:
    if _GLOBBED not in config.stash:
        base = config.inipath.parent if config.inipath else config.rootpath
        found = set()
        for pattern in config.getini(INI_DESIGNS):
            found.update(Path(p).resolve() for p in glob.glob(os.path.join(base, pattern), recursive=True)
                         if os.path.isfile(p))
        config.stash[_GLOBBED] = frozenset(found)
    return config.stash[_GLOBBED]


def is_design(config: pytest.Config, path: Path) -> bool:
    """True when ``path`` is a design spec this project collects: named ``*.design.yaml`` or matched by
    the ``ventctl_designs`` ini patterns."""
    if path.name.endswith(DESIGN_SUFFIXES):
        return True
    return path.suffix in (".yaml", ".yml") and path.resolve() in _designs_by_ini(config)


def pytest_collect_file(file_path: Path, parent: pytest.Collector):
    if is_design(parent.config, file_path):
        return DesignFile.from_parent(parent, path=file_path)
    return None


class DesignFile(pytest.File):
    """A design spec: its ``evaluate`` item and one item per requirement."""

    def collect(self):
        from ventctl.spec import load_spec

        spec = load_spec(self.path)  # a bad spec is a collection error of one line (repr_failure)
        method = spec.controller.tuning.method if spec.controller.tuning else None
        marks = [pytest.mark.slow] if method in SEARCH_METHODS else []
        if self.config.pluginmanager.hasplugin("xdist"):
            marks.append(pytest.mark.xdist_group(name=f"ventctl:{self.path}"))
        names = [EVALUATE_ITEM] + [k for k, v in spec.requirements.model_dump().items() if v is not None]
        for name in names:
            cls = DesignItem if name == EVALUATE_ITEM else RequirementItem
            item = cls.from_parent(self, name=name)
            for m in marks:
                item.add_marker(m)
            yield item

    def repr_failure(self, excinfo):
        from ventctl.errors import VentctlError

        if isinstance(excinfo.value, VentctlError):
            return f"ventctl design spec not valid: {excinfo.value}"
        return super().repr_failure(excinfo)


class DesignFailure(Exception):
    """A design or requirement item's failure: the message is the whole story (no traceback)."""


def _record(node, path: Path, seconds: float | None) -> None:
    """Note on the test that ran it (a user property, which reaches the xdist controller and the
    junit XML) that a design was evaluated: ``(spec path relative to the rootdir, seconds)``."""
    if seconds is not None:
        try:
            rel = Path(path).resolve().relative_to(node.config.rootpath.resolve()).as_posix()
        except ValueError:
            rel = str(path)
        node.user_properties.append((EVALUATED_PROPERTY, (rel, round(seconds, 3))))


class _DesignItemBase(pytest.Item):
    def _evaluation(self):
        cache: DesignCache = self.config.stash[_CACHE]
        ev, seconds = cache.get(self.path)
        _record(self, self.path, seconds)
        return ev

    def repr_failure(self, excinfo, style=None):
        if isinstance(excinfo.value, DesignFailure):
            return str(excinfo.value)
        return super().repr_failure(excinfo, style=style)

    def reportinfo(self):
        return self.path, None, f"{self.name} ({self.path.name})"


class DesignItem(_DesignItemBase):
    """The design itself: its evaluation runs and its simulated closed loop is stable."""

    def runtest(self):
        from ventctl.testing.asserts import design_name, part_of

        ev = self._evaluation()
        closed = part_of(ev, "closed_loop")
        if not part_of(closed, "stable", True):
            raise DesignFailure(f"design {design_name(ev)[0]!r} ({self.path.name}): the simulated closed loop is unstable "
                                f"(peak pressure {part_of(closed, 'max_pressure', float('nan')):.4g} cmH2O)\n"
                                f"  full report  {self.config.stash[_CACHE].report_hint(self.path)}")


class RequirementItem(_DesignItemBase):
    """One requirement of the design, checked on the design's (cached) evaluation."""

    def runtest(self):
        from ventctl.testing.asserts import describe_requirement, design_name

        ev = self._evaluation()
        req = next((r for r in ev.requirements if r.name == self.name), None)
        if req is None:
            raise DesignFailure(f"design {design_name(ev)[0]!r} ({self.path.name}): the evaluation checked no requirement "
                                f"{self.name!r} (checked: {', '.join(r.name for r in ev.requirements) or 'none'})")
        if not req.passed:
            raise DesignFailure(describe_requirement(req, ev, self.config.stash[_CACHE].report_hint(self.path)))


# ------------------------------------------------------------------------------------ the cache
class DesignCache:
    """Evaluations of design specs, one per spec per session, shared by the spec's items and the
    ``ventctl_design`` fixture; with a report directory, each evaluation's report is written there.

    Parameters
    ----------
    report_root : Path or None
        ``--ventctl-report`` directory.
    rootpath : Path
        The pytest rootdir (report folders are named by the spec's path relative to it).
    """

    def __init__(self, report_root: Path | None, rootpath: Path):
        self.report_root = report_root
        self.rootpath = Path(rootpath)
        self._results: dict[Path, object] = {}  # an Evaluation, or the exception its evaluation raised

    def report_dir(self, path: Path) -> Path | None:
        """The report folder of a spec: ``<report root>/<spec path relative to the rootdir, without .yaml>``."""
        if self.report_root is None:
            return None
        p = Path(path).resolve()
        try:
            rel = p.relative_to(self.rootpath.resolve())
        except ValueError:
            rel = Path(p.name)
        return self.report_root / rel.with_suffix("")

    def report_hint(self, path: Path) -> str:
        """Where a spec's full report is, or how to get one."""
        d = self.report_dir(path)
        if d is not None:
            return f"{d / 'report.html'} (results.json beside it)"
        return f"not written: run pytest with --ventctl-report DIR, or `ventctl evaluate {path} --out DIR`"

    def get(self, path: Path):
        """``(evaluation, seconds)`` of a spec: seconds is the evaluation's duration when this call ran
        it, None when it came from the cache. A failed evaluation fails every call with its error (a
        user's error as :class:`DesignFailure`, one line; anything else as raised)."""
        key = Path(path).resolve()
        if key not in self._results:
            from ventctl.errors import VentctlError
            from ventctl.evaluate import evaluate

            t0 = time.perf_counter()
            try:
                ev = evaluate(key)
                d = self.report_dir(key)
                if d is not None:
                    from ventctl.report.evaluation import write_outputs

                    write_outputs(ev, d)
            except (VentctlError, OSError) as e:
                why = f"{type(e).__name__}: {e}" if isinstance(e, OSError) else str(e)
                self._results[key] = DesignFailure(f"evaluation of {Path(path).name} failed: {why}")
            except Exception as e:
                self._results[key] = e
            else:
                self._results[key] = ev
                return ev, time.perf_counter() - t0
        found = self._results[key]
        if isinstance(found, BaseException):
            raise found
        return found, None


# ------------------------------------------------------------------------------------ reporting
class _Summary:
    """Counts the evaluations from the items' reports (on the xdist controller too: reports carry
    their user_properties) and prints one line at the end of the run."""

    def __init__(self, config: pytest.Config):
        self.config = config
        self.evaluated: list[tuple[str, float]] = []

    def pytest_runtest_logreport(self, report: pytest.TestReport) -> None:
        if report.when == "call":
            self.evaluated += [tuple(v) for k, v in report.user_properties if k == EVALUATED_PROPERTY]

    def pytest_terminal_summary(self, terminalreporter) -> None:
        if not self.evaluated:
            return
        specs = {s for s, _ in self.evaluated}
        line = (f"ventctl: {len(self.evaluated)} evaluation(s) of {len(specs)} design(s), "
                f"{sum(v for _, v in self.evaluated):.1f} s")
        root = self.config.stash[_CACHE].report_root
        terminalreporter.write_line(line + (f"; reports in {root}" if root is not None else ""))


# ------------------------------------------------------------------------------------ fixtures
def _resolve(config: pytest.Config, path) -> Path:
    """A path of a fixture argument: ``bundled/...`` is ventctl's bundled data, a relative path is
    relative to the rootdir."""
    p = str(path)
    if p.startswith("bundled/"):
        from ventctl.datapaths import BUNDLED_DATA

        return BUNDLED_DATA / p.removeprefix("bundled/")
    q = Path(p)
    return q if q.is_absolute() else config.rootpath / q


@pytest.fixture()
def ventctl_design(request):
    """``ventctl_design(path)`` -> the :class:`~ventctl.evaluate.Evaluation` of a design spec (path
    relative to the rootdir), from the session's cache shared with the collected design items."""
    cache: DesignCache = request.config.stash[_CACHE]

    def load(path):
        try:
            ev, seconds = cache.get(_resolve(request.config, path))
        except DesignFailure as e:
            pytest.fail(str(e), pytrace=False)
        _record(request.node, _resolve(request.config, path), seconds)
        return ev

    return load


@pytest.fixture(scope="session")
def ventctl_replay(pytestconfig):
    """``ventctl_replay(path)`` -> a :class:`~ventctl.replay.Replay` read from a recording (any format
    ventctl reads; path relative to the rootdir, ``bundled/...`` for ventctl's bundled data), read once
    per session."""
    from functools import lru_cache

    from ventctl.io import read_replay

    @lru_cache(maxsize=None)
    def read(p: Path):
        return read_replay(p)

    return lambda path: read(_resolve(pytestconfig, path))


@pytest.fixture(scope="session")
def ventctl_lung(ventctl_replay):
    """``ventctl_lung(chain, fit_from=None, **params)`` -> a :class:`~ventctl.physics.lung.LungModel`:
    the chain (e.g. ``"single_compartment+rohrer_resistance"``) with the given parameters (user units:
    R cmH2O/(L/s), C mL/cmH2O, ...), or identified from ``fit_from`` (a recording's path or a Replay;
    fitted once per session for a path)."""
    from ventctl.identify.fit import fit
    from ventctl.physics.lung import LungModel

    fitted: dict = {}

    def make(chain: str = "single_compartment", fit_from=None, **params):
        if fit_from is None:
            return LungModel.from_chain(chain, params)
        if not isinstance(fit_from, (str, os.PathLike)):
            return fit(LungModel.from_chain(chain, params or None), fit_from).model
        key = (str(fit_from), chain, tuple(sorted(params.items())))
        if key not in fitted:
            fitted[key] = fit(LungModel.from_chain(chain, params or None), ventctl_replay(fit_from)).model
        return fitted[key]

    return make
