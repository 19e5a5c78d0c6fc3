"""What a benchmark runs: suites of clips, the jobs (method x clip), and their multirun commands.

A *case* is one clip as ``data`` overrides of ``python -m tapkit``; a *job* is a method on a
case plus the overrides common to the whole benchmark. Jobs are identified by their overrides
in Hydra's canonical spelling, which is also what each run records in ``.hydra/overrides.yaml``,
so a finished run is recognised by reading its folder (:mod:`tapkit.bench.collect`).

Hydra's basic sweeper launches the cartesian product of its sweep lists. Launching only the
missing jobs therefore means splitting them into product blocks (:func:`product_blocks`), one
``python -m tapkit -m ...`` per block. Each launch gets its own sweep dir
(``OUT/runs/launch-NNN``): Hydra numbers jobs from 0 in every multirun, so two launches sharing
a sweep dir would write into each other's job folders.
"""

from __future__ import annotations

import os
import re
import shlex
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from tapkit.errors import ConfigError

#: Suites :func:`build_cases` knows.
SUITES = ("synthetic", "surgicalmotion", "tapvid")
#: Launchers by short name -> the ``hydra/launcher`` option (and the package that provides it).
LAUNCHERS = {
    "basic": ("basic", None),
    "joblib": ("joblib", "hydra-joblib-launcher"),
    "submitit_slurm": ("submitit_slurm", "hydra-submitit-launcher"),
    "submitit_local": ("submitit_local", "hydra-submitit-launcher"),
    "slurm_gpu": ("slurm_gpu", "hydra-submitit-launcher"),  # conf/hydra/launcher/slurm_gpu.yaml
    "ray": ("ray", "hydra-ray-launcher"),
}
_PLAIN_VALUE = re.compile(r"^[A-Za-z0-9_./+-]+$")


def quote_value(value: object) -> str:
    """A value as Hydra's override grammar reads it back unchanged.

    Plain names and paths stay as they are; anything else (spaces, commas, colons, quotes, or
    a digit string that must stay a string) is single-quoted.

    >>> quote_value("seq_01"), quote_value("/data/SurgicalMotion"), quote_value("a b,c")
    ('seq_01', '/data/SurgicalMotion', "'a b,c'")
    """
    text = str(value)
    if _PLAIN_VALUE.match(text) and not text.startswith(("+", "-")) and _reads_as(text) == text:
        return text
    return _single_quoted(text)


def _reads_as(text: str) -> object:
    """What Hydra makes of ``key=<text>`` (``01`` is the int 1, ``true`` a bool ...)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    try:
        return OverridesParser.create().parse_override(f"k={text}").value()
    except HydraException:
        return None


def _single_quoted(text: str) -> str:
    # Hydra's rule: backslashes are literal except in a run right before a quote (or the
    # closing quote), which is doubled; quotes are escaped with one backslash.
    text = re.sub(r"(\\+)(?='|$)", lambda m: m.group(1) * 2, text)
    return "'" + text.replace("'", "\\'") + "'"


def canonical_overrides(overrides: Iterable[str]) -> tuple[str, ...]:
    """Overrides in one normalised spelling, for comparing jobs with recorded runs.

    Each override is parsed by Hydra's own parser, and its value written back from the parsed
    value: strings as Python literals (so ``x``, ``'x'`` and ``"x"`` agree, while ``0`` and
    ``'0'`` still differ), anything else as Hydra spells it. Order is kept.

    >>> canonical_overrides(["data=demo", "data.seed=0", 'data.video="0"'])
    ("data='demo'", 'data.seed=0', "data.video='0'")

    Raises:
        ConfigError: an override Hydra cannot parse, or a sweep (``a=1,2``) where a single
            job's override is expected.
    """
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.core.override_parser.types import OverrideType
    from hydra.errors import HydraException

    prefix = {OverrideType.ADD: "+", OverrideType.FORCE_ADD: "++", OverrideType.DEL: "~"}
    overrides = list(overrides)
    try:
        parsed = OverridesParser.create().parse_overrides(overrides)
    except HydraException as exc:
        raise ConfigError(f"cannot parse overrides {overrides}: {exc}") from exc
    canonical = []
    for override in parsed:
        if override.is_sweep_override():
            raise ConfigError(
                f"{override.input_line!r} is a sweep; a benchmark job takes single values",
                hint="list sweep values with the bench's own options (--methods, --seeds ...)",
            )
        value = override.value()
        if isinstance(value, str):
            text = repr(value)
        elif value is None and override.type is OverrideType.DEL:
            text = ""
        else:
            text = override.get_value_element_as_str()
        canonical.append(f"{prefix.get(override.type, '')}{override.key_or_group}={text}")
    return tuple(canonical)


def job_key(overrides: Iterable[str]) -> frozenset[str]:
    """The identity of a job: its canonical overrides, order ignored."""
    return frozenset(canonical_overrides(overrides))


def split_key_value(override: str) -> tuple[str, str]:
    """``"data.seed=0"`` -> ``("data.seed", "0")`` (the key keeps a ``+`` prefix)."""
    key, sep, value = override.partition("=")
    if not sep:
        raise ConfigError(f"override {override!r} has no '='", hint="write key=value")
    return key, value


@dataclass(frozen=True)
class Case:
    """One clip of a suite.

    Attributes:
        name: the clip's name as runs report it (``sequence`` in metrics.json).
        overrides: ``data`` overrides selecting it, e.g. ``("data=demo", "data.seed=0")``.
    """

    name: str
    overrides: tuple[str, ...]


@dataclass(frozen=True)
class Job:
    """A method on a case.

    Attributes:
        method: the ``+method`` option.
        case: the clip.
        overrides: every task override of the run, ``+method=...`` first.
    """

    method: str
    case: Case
    overrides: tuple[str, ...]

    @property
    def key(self) -> frozenset[str]:
        return job_key(self.overrides)


def synthetic_cases(
    seeds: Sequence[int] = (0, 1, 2), difficulties: Sequence[str] = ("easy", "medium", "hard")
) -> list[Case]:
    """The embedded synthetic scenes, one per seed and difficulty (``data=demo``).

    >>> [c.name for c in synthetic_cases([0], ["easy", "hard"])]
    ['synthetic_seed0_easy', 'synthetic_seed0_hard']
    """
    from tapkit.synthetic import DIFFICULTY_LEVELS

    for level in difficulties:
        if level not in DIFFICULTY_LEVELS:
            raise ConfigError(
                f"unknown difficulty {level!r}", hint=f"use {', '.join(DIFFICULTY_LEVELS)}"
            )
    return [
        Case(
            name=f"synthetic_seed{int(seed)}_{level}",
            overrides=("data=demo", f"data.seed={int(seed)}", f"data.difficulty={level}"),
        )
        for level in difficulties
        for seed in seeds
    ]


def _choose(
    requested: Sequence[str] | None, available: list[str], missing: str, shown: int | None = None
) -> list[str]:
    """The requested names (every available one when none is), all of which must be available.

    Raises:
        ConfigError: ``<missing> <the unknown names>``, listing the first ``shown`` available.
    """
    chosen = [str(name) for name in requested] if requested else available
    unknown = [name for name in chosen if name not in available]
    if unknown:
        raise ConfigError(
            f"{missing} {', '.join(unknown)}",
            hint=f"available: {', '.join(available[:shown]) or '(none)'}",
        )
    return chosen


def surgicalmotion_cases(
    root: str | os.PathLike, sequences: Sequence[str] | None = None
) -> list[Case]:
    """Every sequence of a SurgicalMotion dataset root (``data=surgicalmotion``).

    Raises:
        DataError: ``ROOT/data`` is missing. ConfigError: a requested sequence is not there.
    """
    from tapkit.data.surgicalmotion import list_sequences

    root = Path(root).expanduser().resolve()
    chosen = _choose(sequences, list_sequences(root), f"{root} has no sequence")
    return [
        Case(
            name=seq,
            overrides=(
                "data=surgicalmotion",
                f"data.root={quote_value(root)}",
                f"data.sequence={quote_value(seq)}",
            ),
        )
        for seq in chosen
    ]


def tapvid_cases(path: str | os.PathLike, videos: Sequence[str] | None = None) -> list[Case]:
    """Every video of a TAP-Vid pkl (``data=tapvid``).

    Names are always quoted, so a Kinetics position such as ``'12'`` stays a name.
    """
    from tapkit.data.tapvid import list_tapvid_videos

    path = Path(path).expanduser().resolve()
    chosen = _choose(videos, list_tapvid_videos(path), f"{path} has no video", shown=30)
    return [
        Case(
            name=video,
            overrides=(
                "data=tapvid",
                f"data.path={quote_value(path)}",
                f"data.video={_single_quoted(video)}",
            ),
        )
        for video in chosen
    ]


def build_jobs(
    methods: Sequence[str], cases: Sequence[Case], common: Sequence[str] = ()
) -> list[Job]:
    """Every method on every case, with the common overrides appended (in that order)."""
    if not methods:
        raise ConfigError("no method given", hint="e.g. --methods flow_chain,omnimotion,surgmotion")
    if not cases:
        raise ConfigError("the suite has no clip")
    return [
        Job(method=m, case=c, overrides=(f"+method={m}", *c.overrides, *common))
        for m in methods
        for c in cases
    ]


#: Table III's rows, the paper's order: the ``+experiment/ablation`` options
#: (conf/experiment/ablation/*.yaml). "all" is the method itself.
ABLATION_ROWS = ("none", "mask", "mask_arap", "mask_lt", "arap_lt", "all")


def ablation_jobs(
    method: str,
    cases: Sequence[Case],
    common: Sequence[str] = (),
    rows: Sequence[str] = ABLATION_ROWS,
) -> list[Job]:
    """The ablation rows of ``method`` on every case (Table III).

    Row "all" is the method's own job (the same overrides as :func:`build_jobs` gives it), so
    a benchmark that runs the method anyway does not run it twice; every other row adds
    ``+experiment/ablation=<row>``.

    >>> [j.overrides[2:] for j in ablation_jobs("surgmotion", [Case("c", ("data=demo",))],
    ...                                           rows=("none", "all"))]
    [('+experiment/ablation=none',), ()]
    """
    unknown = [row for row in rows if row not in ABLATION_ROWS]
    if unknown:
        raise ConfigError(
            f"unknown ablation row(s) {', '.join(unknown)}",
            hint=f"choose from {', '.join(ABLATION_ROWS)}",
        )
    jobs = []
    for case in cases:
        for row in rows:
            extra = () if row == "all" else (f"+experiment/ablation={row}",)
            jobs.append(
                Job(method=method, case=case,
                    overrides=(f"+method={method}", *case.overrides, *extra, *common))
            )
    return jobs


def product_blocks(jobs: Sequence[Job]) -> list[dict[str, list[str]]]:
    """Split jobs into blocks that are each a cartesian product of override values.

    Each block maps an override key (``+method``, ``data.seed`` ...) to its values, in the order
    the jobs give them; the product of a block's lists is exactly a subset of the jobs, and the
    blocks together cover every job once. All jobs missing is one block; one method missing on
    all clips, or one clip missing for all methods, is one block too.
    """
    groups: dict[tuple[str, ...], list[dict[str, str]]] = {}
    for job in jobs:
        pairs = [split_key_value(o) for o in job.overrides]
        groups.setdefault(tuple(k for k, _ in pairs), []).append(dict(pairs))
    blocks: list[dict[str, list[str]]] = []
    for keys, assignments in groups.items():
        blocks.extend(_blocks(assignments, list(keys)))
    return blocks


def _blocks(assignments: list[dict[str, str]], keys: list[str]) -> list[dict[str, list[str]]]:
    if not keys:
        return [{}]
    first, rest = keys[0], keys[1:]
    by_rest: dict[tuple[str, ...], list[str]] = {}
    for assignment in assignments:
        values = by_rest.setdefault(tuple(assignment[k] for k in rest), [])
        if assignment[first] not in values:
            values.append(assignment[first])
    by_values: dict[tuple[str, ...], list[tuple[str, ...]]] = {}
    for rest_values, firsts in by_rest.items():
        by_values.setdefault(tuple(firsts), []).append(rest_values)
    blocks = []
    for firsts, rest_list in by_values.items():
        sub = [dict(zip(rest, values)) for values in rest_list]
        for block in _blocks(sub, rest):
            blocks.append({first: list(firsts), **block})
    return blocks


@dataclass
class LaunchOptions:
    """How a multirun is launched.

    Attributes:
        launcher: a key of :data:`LAUNCHERS` (``basic`` runs jobs one after another).
        jobs: joblib: jobs at once (``hydra.launcher.n_jobs``); None: the launcher's default.
        hydra_overrides: extra ``hydra.*`` / ``hydra/...`` overrides (e.g. SLURM partition).
        program: the command that runs tapkit (the test suite substitutes a stand-in).
    """

    launcher: str = "joblib"
    jobs: int | None = None
    hydra_overrides: Sequence[str] = ()
    program: Sequence[str] = field(default_factory=lambda: [sys.executable, "-m", "tapkit"])


def multirun_command(
    block: dict[str, list[str]], sweep_dir: str | os.PathLike, options: LaunchOptions
) -> list[str]:
    """The ``python -m tapkit -m ...`` argv that runs one product block.

    >>> cmd = multirun_command({"+method": ["a", "b"], "data": ["demo"], "data.seed": ["0", "1"]},
    ...                        "/out/runs/launch-001", LaunchOptions(program=["tapkit"]))
    >>> " ".join(cmd)
    'tapkit -m +method=a,b data=demo data.seed=0,1 hydra.sweep.dir=/out/runs/launch-001 hydra/launcher=joblib'
    """
    if options.launcher not in LAUNCHERS:
        raise ConfigError(
            f"unknown launcher {options.launcher!r}", hint=f"use one of {', '.join(LAUNCHERS)}"
        )
    argv = [*options.program, "-m"]
    argv += [f"{key}={','.join(values)}" for key, values in block.items()]
    argv.append(f"hydra.sweep.dir={quote_value(Path(sweep_dir))}")
    option, _ = LAUNCHERS[options.launcher]
    if option != "basic":
        argv.append(f"hydra/launcher={option}")
    if options.jobs is not None and options.launcher == "joblib":
        argv.append(f"hydra.launcher.n_jobs={int(options.jobs)}")
    argv += list(options.hydra_overrides)
    return argv


def shell_line(argv: Sequence[str]) -> str:
    """The argv as one line to paste into a shell."""
    return " ".join(shlex.quote(a) for a in argv)


def check_launcher_installed(launcher: str) -> None:
    """Raise a clear error when the launcher's Hydra plugin is not importable."""
    from tapkit.errors import TapkitError

    option, package = LAUNCHERS.get(launcher, (None, None))
    if option is None:
        raise ConfigError(
            f"unknown launcher {launcher!r}", hint=f"use one of {', '.join(LAUNCHERS)}"
        )
    if package is None:
        return
    module = "hydra_plugins." + package.replace("-", "_")
    import importlib.util

    if importlib.util.find_spec(module) is None:
        raise TapkitError(
            f"--launcher {launcher} needs the Hydra plugin {package}, which is not installed",
            hint=f"pip install {package}",
        )
