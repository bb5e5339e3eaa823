"""Run configuration: frozen dataclasses loaded from TOML and validated on load.

A config file has the sections ``[env]``, ``[agent]``, ``[train]``, ``[log]`` and ``[eval]``; every
key is optional and falls back to the defaults below. ``[env]`` holds ``name`` plus any override
accepted by ``envs.make(name, **overrides)`` (those are checked by the env itself when it is built).
Overrides from the command line (``--set agent.learning_rate=3e-4``) are parsed as TOML values.
Any unknown key, wrong type or out-of-range value raises ``bac.base.errors.UserError`` naming
the key.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bac.base.errors import UserError
from bac.base.fields import allowed, check_field, suggest
from bac.base.sections import (  # noqa: F401 - the sections are read as config.<name> too
    BENCHMARK_METHODS,
    LOSSES_OF_KIND,
    RUN_SECTIONS,
    SECTIONS,
    AgentConfig,
    BenchmarkConfig,
    EnvSection,
    EvalConfig,
    LogConfig,
    TrainConfig,
)


@dataclass(frozen=True)
class Config:
    env: EnvSection = EnvSection()
    agent: AgentConfig = AgentConfig()
    train: TrainConfig = TrainConfig()
    log: LogConfig = LogConfig()
    eval: EvalConfig = EvalConfig()
    benchmark: BenchmarkConfig = BenchmarkConfig()

    @property
    def steps_per_update(self) -> int:
        """Env steps consumed by one update (all envs)."""
        return self.train.num_envs * self.agent.rollout_steps

    @property
    def num_updates(self) -> int:
        return max(1, math.ceil(self.train.total_env_steps / self.steps_per_update))


_SECTION_TYPES = {"env": EnvSection, "agent": AgentConfig, "train": TrainConfig,
                  "log": LogConfig, "eval": EvalConfig, "benchmark": BenchmarkConfig}


def env_overrides(cfg: Config) -> dict:
    """The ``[env]`` keys other than ``name``, as keyword arguments for ``envs.make``."""
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in cfg.env.overrides}


def _env_keys() -> list[str]:
    """The override keys ``envs.make`` accepts (from the env's own config)."""
    from envs.config import EnvConfig as EnvSettings

    return [f.name for f in dataclasses.fields(EnvSettings) if f.name != "world"]


def _section(name: str, cls, table: Any):
    if not isinstance(table, dict):
        raise UserError(f"{name}: expected a table of keys, got {table!r}")
    known = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    if name == "env":
        extra = {k: v for k, v in table.items() if k not in known or k == "overrides"}
        table = {k: v for k, v in table.items() if k not in extra}
        env_keys = _env_keys()
        for k, v in extra.items():
            if k not in env_keys:
                raise UserError(f"env.{k}: unknown key{suggest(k, env_keys + ['name'], 'env.')} "
                                f"(known: name, {', '.join(env_keys)})")
            if isinstance(v, dict):
                raise UserError(f"env.{k}: nested tables are not supported as env overrides")
        kwargs["overrides"] = tuple(sorted(
            (k, tuple(v) if isinstance(v, list) else v) for k, v in extra.items()))
    for key, value in table.items():
        if key not in known:
            close = ", ".join(sorted(known))
            raise UserError(f"{name}.{key}: unknown key{suggest(key, known, name + '.')} "
                            f"(known: {close})")
        kwargs[key] = check_field(f"{name}.{key}", known[key], value)
    return cls(**kwargs)


def check_value(section: str, key: str, value):
    """``section.key = value`` checked as a config file's would be (the field's ``_spec``):
    the normalised value, or a one-line UserError naming the key. For settings built outside
    a config file (e.g. ``bac.eval.settings.EvalSettings``), so both give the same errors."""
    fields = {f.name: f for f in dataclasses.fields(_SECTION_TYPES[section])}
    return check_field(f"{section}.{key}", fields[key], value)


def from_dict(data: dict) -> Config:
    """Build and validate a Config from a parsed TOML document."""
    for key in data:
        if key not in SECTIONS:
            raise UserError(f"{key}: unknown section{suggest(key, SECTIONS)} "
                            f"(known: {', '.join(SECTIONS)})")
    sections = {name: _section(name, cls, data.get(name, {}))
                for name, cls in _SECTION_TYPES.items()}
    cfg = Config(**sections)
    if cfg.agent.rollout_steps % cfg.agent.actor_microbatches:
        # Parts are whole rollout steps, so batch norm sees the same N envs as when acting.
        raise UserError(f"agent.actor_microbatches: must divide agent.rollout_steps "
                        f"({cfg.agent.rollout_steps}), got {cfg.agent.actor_microbatches}")
    if -1.0 < cfg.agent.actor_max_grad_norm < 0.0:
        raise UserError("agent.actor_max_grad_norm: must be -1 (agent.max_grad_norm), 0 "
                        f"(no clip) or > 0, got {cfg.agent.actor_max_grad_norm}")
    allowed_losses = LOSSES_OF_KIND[cfg.agent.kind]
    if cfg.agent.loss not in allowed_losses:
        raise UserError(f"agent.loss: {cfg.agent.loss!r} is not a loss of agent.kind = "
                        f"{cfg.agent.kind!r} (its losses: {', '.join(allowed_losses)})")
    if cfg.train.total_env_steps < cfg.steps_per_update:
        # one update is the smallest run; rounding 5 up to 256 silently surprised users
        raise UserError(f"train.total_env_steps: {cfg.train.total_env_steps} is less than one "
                        f"update; the minimum is {cfg.steps_per_update} (train.num_envs "
                        f"{cfg.train.num_envs} x agent.rollout_steps {cfg.agent.rollout_steps})")
    if cfg.log.segment_updates < cfg.log.every_updates:
        raise UserError("log.segment_updates: must be >= log.every_updates "
                        f"({cfg.log.every_updates}), got {cfg.log.segment_updates}")
    return cfg


def parse_override(text: str) -> tuple[list[str], Any]:
    """Parse ``section.key=VALUE`` with VALUE as a TOML value (bare words become strings)."""
    if "=" not in text:
        raise UserError(f"--set {text}: expected section.key=VALUE")
    dotted, raw = text.split("=", 1)
    path = dotted.strip().split(".")
    if len(path) != 2 or not all(path):
        raise UserError(f"--set {text}: key must be section.key (e.g. agent.learning_rate)")
    if path[0] not in SECTIONS:
        raise UserError(f"--set {text}: unknown section {path[0]!r}"
                        f"{suggest(path[0], SECTIONS)} (known: {', '.join(SECTIONS)})")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        if not raw.strip() or not raw.strip().replace("_", "").replace("-", "").isalnum():
            raise UserError(f"--set {text}: {raw!r} is not a TOML value") from None
        value = raw.strip()  # bare word, e.g. env.name=maze
    return path, value


def load_dict(path: str | Path) -> dict:
    """Read a TOML file into a dict; every failure is a one-line UserError."""
    p = Path(path)
    if not p.is_file():
        raise UserError(f"{p}: config file not found")
    try:
        return tomllib.loads(p.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise UserError(f"{p}: not valid TOML ({str(e).splitlines()[0]})") from None


def load(path: str | Path | None = None, overrides: list[str] = ()) -> Config:
    """Load a config file (or the defaults when ``path`` is None) and apply ``--set`` overrides."""
    data = load_dict(path) if path is not None else {}
    for text in overrides:
        (section, key), value = parse_override(text)
        table = data.setdefault(section, {})
        if not isinstance(table, dict):
            raise UserError(f"{section}: expected a table of keys")
        table[key] = value
    return from_dict(data)


# --------------------------------------------------------------------------------------------
# serialisation


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")


def to_dict(cfg: Config) -> dict:
    """Plain nested dict (TOML-shaped; env overrides flattened into [env])."""
    out = {}
    for name in SECTIONS:
        sec = getattr(cfg, name)
        d = {f.name: getattr(sec, f.name) for f in dataclasses.fields(sec) if f.name != "overrides"}
        if name == "env":
            d.update(dict(sec.overrides))
        out[name] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}
    return out


def to_toml(cfg: Config, sections=SECTIONS) -> str:
    """The resolved config as TOML text; ``from_dict(tomllib.loads(to_toml(c))) == c``.

    ``sections``: only these sections (the others then load as their defaults)."""
    lines = ["# resolved bac config (every key explicit)"]
    for name, table in to_dict(cfg).items():
        if name not in sections:
            continue
        lines.append(f"\n[{name}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in table.items()]
    return "\n".join(lines) + "\n"


PLACEMENT_KEYS = ("devices", "seeds_loop", "coordinator_address", "num_processes", "process_id")
# Keys added after runs were recorded (issue 38): hashed only when set, so the hash (and the
# resume check) of a run that predates them is unchanged.
HASHED_WHEN_SET = (("agent", "dropout"), ("agent", "train_noise_sigma_max"),
                   ("eval", "fallback_quantile"))


def config_hash(cfg: Config) -> str:
    """sha256 of the resolved TOML of the RUN_SECTIONS without the placement keys (nor the
    HASHED_WHEN_SET keys at their defaults), first 16 hex digits ([benchmark] changes no run,
    so it is not hashed)."""
    neutral = dataclasses.replace(cfg, train=dataclasses.replace(
        cfg.train, **{k: getattr(TrainConfig, k) for k in PLACEMENT_KEYS}))
    kept, section = [], ""
    for line in to_toml(neutral, RUN_SECTIONS).splitlines(keepends=True):
        section = line.strip()[1:-1] if line.startswith("[") else section
        key = line.split(" = ", 1)[0]
        if not ((section, key) in HASHED_WHEN_SET and getattr(getattr(cfg, section), key)
                == getattr(_SECTION_TYPES[section], key)):
            kept.append(line)
    text = "".join(kept)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def with_train(cfg: Config, **fields) -> Config:
    """``cfg`` with these ``[train]`` fields replaced, checked as a config file's would be
    (``dataclasses.replace`` alone would take any value: the sections check in ``from_dict``)."""
    data = to_dict(cfg)
    return from_dict({**data, "train": {**data["train"], **fields}})


def with_seed(cfg: Config, seed: int) -> Config:
    """The single-seed config of one member of a ``train.seeds = N`` run."""
    return with_train(cfg, seed=seed, seeds=1)


def describe_fields(sections=SECTIONS, defaults: Config | None = None) -> str:
    """Help text listing every key of ``sections`` with default, allowed values and meaning.

    ``defaults``: show this config's values instead of the built-in defaults.
    ``[env]`` lists ``name`` and every ``envs.make`` override (from the env's own table).
    """
    lines = []
    for name in sections:
        for f in dataclasses.fields(_SECTION_TYPES[name]):
            if f.name == "overrides":
                continue
            doc = f.metadata.get("doc", "")
            value = f.default if defaults is None else getattr(getattr(defaults, name), f.name)
            lines.append(f"  {name}.{f.name} = {_toml_value(value)}  [{allowed(f)}]  "
                         f"{doc}".rstrip())
        if name == "env":
            from envs.config import describe_overrides

            for key, default, rule, doc in describe_overrides():
                lines.append(f"  env.{key} = {_toml_value(default)}  [{rule}]  {doc}".rstrip())
    return "\n".join(lines)
