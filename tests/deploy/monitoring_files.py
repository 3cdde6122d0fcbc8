"""Readers for the monitoring files (deploy/grafana, deploy/prometheus) and a small PromQL reader: the metric names
an expression selects, the labels its aggregation keeps, the labels a Grafana legend names."""

from __future__ import annotations

import json
import re
from pathlib import Path

import yaml

REPO_ROOT = Path(__file__).resolve().parents[2]
GRAFANA_DIR = REPO_ROOT / "deploy" / "grafana"
DASHBOARD_FILE = GRAFANA_DIR / "dashboards" / "lens-farm.json"
DATASOURCES_FILE = GRAFANA_DIR / "provisioning" / "datasources" / "prometheus.yaml"
DASHBOARD_PROVIDERS_FILE = GRAFANA_DIR / "provisioning" / "dashboards" / "lens.yaml"
PROMETHEUS_CONFIG = REPO_ROOT / "deploy" / "prometheus" / "prometheus.yml"

GRAFANA_VARIABLES = {"$__rate_interval": "1m", "$__interval": "15s", "$__range": "10m"}
"""Grafana's built-in interval variables, replaced by values Prometheus accepts."""
PROMQL_KEYWORDS = {"by", "without", "on", "ignoring", "group_left", "group_right", "bool", "and", "or", "unless",
                   "offset", "inf", "nan"}
_NAME = re.compile(r"[a-zA-Z_:][a-zA-Z0-9_:]*")


def dashboard() -> dict:
    return json.loads(DASHBOARD_FILE.read_text())


def yaml_file(path: Path) -> dict:
    return yaml.safe_load(path.read_text())


def dashboard_targets(model: dict) -> list[tuple[dict, dict]]:
    """(panel, target) for every query of every panel."""
    return [(panel, target) for panel in model["panels"] for target in panel.get("targets", [])]


def grafana_to_promql(expr: str) -> str:
    for variable, value in GRAFANA_VARIABLES.items():
        expr = expr.replace(variable, value)
    return expr


def metric_names(expr: str) -> set[str]:
    """Metric names selected by a PromQL expression: identifiers that are not functions, keywords, label names
    (inside `{...}` or a `by (...)` clause), durations (inside `[...]`) or strings."""
    text = re.sub(r'"(?:[^"\\]|\\.)*"', '""', expr)
    text = re.sub(r"\{[^}]*\}", " ", text)
    text = re.sub(r"\b(by|without|on|ignoring|group_left|group_right)\s*\([^)]*\)", " ", text)
    text = re.sub(r"\[[^\]]*\]", " ", text)
    names = set()
    for match in _NAME.finditer(text):
        word = match.group(0)
        if text[match.end():].lstrip().startswith("(") or word.lower() in PROMQL_KEYWORDS:
            continue
        if match.start() > 0 and text[match.start() - 1] in "$.0123456789":
            continue  # a Grafana variable or the exponent/unit of a number
        names.add(word)
    return names


def kept_labels(expr: str) -> set[str] | None:
    """The labels the outermost `by (...)` aggregation keeps, None when the expression has none."""
    match = re.search(r"\bby\s*\(([^)]*)\)", expr)
    return None if match is None else {label.strip() for label in match.group(1).split(",") if label.strip()}


def legend_labels(legend: str) -> set[str]:
    """Labels a Grafana legend format names (`{{queue}} priority {{priority}}`)."""
    return set(re.findall(r"\{\{\s*([a-zA-Z_][a-zA-Z0-9_]*)\s*\}\}", legend))
