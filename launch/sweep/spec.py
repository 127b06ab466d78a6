"""SPEC.toml of ``corral sweep``: a base scenario, an engine, seeds, and a grid and/or a seeded random
sample over any scenario field (a dotted path, as ``Scenario.replace`` takes it). docs/sweep.md.

A cell is one point of the grid (times one drawn point of the sample) and one seed. Its id is a
digest of its parameters and seed only, so a sweep resumed with the same SPEC finds its finished cells.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Discriminator, Field, Tag, ValidationError, model_validator

from protocol.scenario import Scenario, ScenarioError, bundled_scenarios, load_scenario

__all__ = ["SweepSpec", "Cell", "load_spec", "make_cells", "spec_digest", "MAX_CELLS"]

MAX_CELLS = 100_000
"""Cells a SPEC may make: past that a slip (seeds up to 1e9) is likelier than intent."""

_RESERVED = {"seed": "use seeds", "name": "the cells keep the base scenario's name", "schema": "fixed"}


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class SeedRange(_Model):
    first: Annotated[int, Field(ge=0)]
    last: Annotated[int, Field(ge=0)]
    """Inclusive."""

    @model_validator(mode="after")
    def _order(self) -> "SeedRange":
        if self.last < self.first:
            raise ValueError(f"last = {self.last} is below first = {self.first}")
        return self


class Range(_Model):
    """One sampled field: uniform on [low, high] (integers when both are integers; log-uniform with
    ``log``), or one of ``choices``."""

    low: int | float | None = None
    high: int | float | None = None
    log: bool = False
    choices: Annotated[list[Any], Field(min_length=1)] | None = None

    @model_validator(mode="after")
    def _one_kind(self) -> "Range":
        if self.choices is not None:
            if self.low is not None or self.high is not None or self.log:
                raise ValueError("give either choices or low and high, not both")
            return self
        if self.low is None or self.high is None:
            raise ValueError("needs low and high (or choices)")
        if not (math.isfinite(self.low) and math.isfinite(self.high) and self.low <= self.high):
            raise ValueError(f"needs finite low <= high, got [{self.low}, {self.high}]")
        if self.log and self.low <= 0:
            raise ValueError(f"log needs low > 0, got {self.low}")
        return self

    def draw(self, rng: np.random.Generator):
        if self.choices is not None:
            return self.choices[int(rng.integers(len(self.choices)))]
        if isinstance(self.low, int) and isinstance(self.high, int) and not self.log:
            return int(rng.integers(self.low, self.high + 1))
        if self.log:
            return float(math.exp(rng.uniform(math.log(self.low), math.log(self.high))))
        return float(rng.uniform(self.low, self.high))


class Sample(_Model):
    cells: Annotated[int, Field(ge=1, le=MAX_CELLS)]
    """Points drawn (each run on every seed)."""
    seed: Annotated[int, Field(ge=0)]
    """The draw's own seed (numpy's default_rng): the same SPEC draws the same points everywhere."""
    ranges: Annotated[dict[str, Range], Field(min_length=1)]


class Heatmap(_Model):
    rows: str
    columns: str


class SweepSpec(_Model):
    schema_: Literal["corral.sweep/1"] = Field(alias="schema")
    scenario: str
    """The base scenario: a bundled name, or a TOML path (relative to the SPEC's folder)."""
    engine: str = "inprocess"
    """An engine of launch.run.ENGINES."""
    duration_s: Annotated[float, Field(gt=0, allow_inf_nan=False)] | None = None
    """Overrides run.duration_s of every cell [s]."""
    seeds: Annotated[Annotated[list[Annotated[int, Field(ge=0)]], Field(min_length=1), Tag("list")]
                     | Annotated[SeedRange, Tag("range")],
                     Discriminator(lambda v: "list" if isinstance(v, list) else "range")]
    """A list, or {first, last} (inclusive)."""
    grid: dict[str, Annotated[list[Any], Field(min_length=1)]] = {}
    """Field -> its values; the cells are their product (in the order written)."""
    sample: Sample | None = None
    heatmap: Heatmap | None = None
    """The breach heatmap's axes (default: the first two swept fields, or the first and the seed)."""

    @model_validator(mode="after")
    def _check(self) -> "SweepSpec":
        from launch.run import ENGINES

        if self.engine not in ENGINES:
            raise ValueError(f"engine: {self.engine!r} is not one of {', '.join(ENGINES)}")
        seeds = self.seed_list
        if len(set(seeds)) != len(seeds):
            raise ValueError("seeds: a seed is repeated")
        for section, fields in (("grid", self.grid), ("sample.ranges", self.sample.ranges if self.sample else {})):
            for field in fields:
                if field.split(".")[0] in _RESERVED:
                    raise ValueError(f"{section}.{field}: not sweepable ({_RESERVED[field.split('.')[0]]})")
                if self.duration_s is not None and field == "run.duration_s":
                    raise ValueError(f"{section}.{field}: also set by duration_s")
        both = set(self.grid) & set(self.sample.ranges if self.sample else ())
        if both:
            raise ValueError(f"sample.ranges.{sorted(both)[0]}: also in grid")
        for field, values in self.grid.items():
            keys = [json.dumps(v, sort_keys=True) for v in values]
            if len(set(keys)) != len(keys):
                raise ValueError(f"grid.{field}: a value is repeated")
        n = math.prod(len(v) for v in self.grid.values()) * (self.sample.cells if self.sample else 1) * len(seeds)
        if n > MAX_CELLS:
            raise ValueError(f"seeds x grid x sample: {n} cells, over {MAX_CELLS}")
        return self

    @property
    def seed_list(self) -> list[int]:
        if isinstance(self.seeds, SeedRange):
            return list(range(self.seeds.first, self.seeds.last + 1))
        return list(self.seeds)

    @property
    def fields(self) -> list[str]:
        """The swept fields, grid first."""
        return list(self.grid) + (list(self.sample.ranges) if self.sample else [])


@dataclass(frozen=True)
class Cell:
    index: int
    params: tuple[tuple[str, Any], ...]
    """(dotted field, value) in SweepSpec.fields order."""
    seed: int

    @property
    def id(self) -> str:
        key = json.dumps({"params": dict(self.params), "seed": self.seed}, sort_keys=True)
        return hashlib.sha256(key.encode()).hexdigest()[:16]


def _one_line(err: ValidationError) -> str:
    e = err.errors()[0]
    loc = ".".join(str(x) for x in e["loc"] if not str(x).startswith("function-after") and x not in ("list", "range"))
    msg = "unknown key" if e["type"] == "extra_forbidden" else e["msg"].removeprefix("Value error, ")
    more = f" (and {len(err.errors()) - 1} more)" if len(err.errors()) > 1 else ""
    return (f"{loc}: {msg}" if loc and not msg.startswith(loc) else msg) + more


def _has_field(data: dict, dotted: str) -> bool:
    node = data
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return False
        node = node[part]
    return True


def load_spec(path: Path) -> tuple[SweepSpec, Scenario]:
    """(the SPEC, its base scenario), or ScenarioError naming the SPEC's field."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as err:
        raise ScenarioError(f"{path}: cannot read it: {getattr(err, 'strerror', None) or err}") from None
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"{path}: not valid TOML: {err}") from None
    try:
        spec = SweepSpec.model_validate(data)
    except ValidationError as err:
        raise ScenarioError(f"{path}: {_one_line(err)}") from None
    local = path.parent / spec.scenario
    name = str(local) if spec.scenario not in bundled_scenarios() and local.is_file() else spec.scenario
    try:
        base = load_scenario(name, duration_s=spec.duration_s)
    except ScenarioError as err:
        raise ScenarioError(f"{path}: scenario: {err}") from None
    dump = base.model_dump(by_alias=True)
    for section, fields in (("grid", spec.grid), ("sample.ranges", spec.sample.ranges if spec.sample else {})):
        for field in fields:
            if not _has_field(dump, field):
                raise ScenarioError(f"{path}: {section}.{field}: no such field in scenario {base.name!r}")
    for axis in (spec.heatmap.rows, spec.heatmap.columns) if spec.heatmap else ():
        if axis not in spec.fields + ["seed"]:
            raise ScenarioError(f"{path}: heatmap: {axis!r} is neither a swept field nor seed")
    return spec, base


def make_cells(spec: SweepSpec) -> list[Cell]:
    """Every cell, in a fixed order: grid points (product, in the order written) x sample points x seeds."""
    grid = [tuple(zip(spec.grid, values)) for values in itertools.product(*spec.grid.values())]
    drawn = [()]
    if spec.sample:
        rng = np.random.default_rng(spec.sample.seed)
        drawn = [tuple((f, r.draw(rng)) for f, r in spec.sample.ranges.items()) for _ in range(spec.sample.cells)]
    points = [g + d for g in grid for d in drawn]
    cells = [Cell(i, p, s) for i, (p, s) in enumerate((p, s) for p in points for s in spec.seed_list)]
    if len({c.id for c in cells}) != len(cells):
        raise ScenarioError("sample: two drawn cells are the same (draw more distinct values: widen the ranges)")
    return cells


def spec_digest(spec: SweepSpec, base: Scenario) -> str:
    """What a sweep's results depend on: the SPEC (its plots aside) and its base scenario as loaded."""
    text = json.dumps({"spec": spec.model_dump(by_alias=True, exclude={"heatmap"}),
                       "base": base.model_dump(by_alias=True)},
                      sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()
