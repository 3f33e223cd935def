"""The reproduction report: figures, numbers and Markdown from the results of the studies.

:func:`build_sections` turns the task results of :mod:`flexmpc_ros.analysis.studies` into one
:class:`Section` per study; :func:`evaluate_targets` checks the figures against the targets of
spec/benchmarks.md; :func:`write_report` writes ``report.md`` and ``report.json``.

The modules, in the order a section is made: :mod:`.numbers` (each study's numbers, the part
of ``report.json``, and the arrays its figures draw), :mod:`.figures` (functions of arrays and
labels that write the PNG files), :mod:`.prose` (each study's Markdown from its numbers),
:mod:`.sections` (the three put together, per study), :mod:`.targets` (the verdicts),
:mod:`.document` (the two files); :mod:`.schema` is the contract of ``report.json``,
:mod:`.markdown` and :mod:`.presentation` hold what the text and the figures share.
"""
from __future__ import annotations

from .document import render_markdown, write_report
from .markdown import fmt
from .numbers import (
    OBSERVER_FEW_MS,
    PID_SETTLE_FACTOR,
    ROBUST_SETTLE_FACTOR,
    TABLE2_KEYS,
    settle_ratio,
    table2_rows,
)
from .schema import (
    NULLABLE_KEYS,
    NULLABLE_PARENTS,
    STUDY_KEYS,
    Section,
    clean_json,
    null_is_documented,
    run_records,
)
from .sections import SECTION_INPUTS, build_section, build_sections, section_inputs
from .targets import evaluate_targets

__all__ = [
    "NULLABLE_KEYS", "NULLABLE_PARENTS", "OBSERVER_FEW_MS", "PID_SETTLE_FACTOR",
    "ROBUST_SETTLE_FACTOR", "SECTION_INPUTS", "STUDY_KEYS", "TABLE2_KEYS", "Section",
    "build_section", "build_sections", "clean_json", "evaluate_targets", "fmt",
    "null_is_documented", "render_markdown", "run_records", "section_inputs", "settle_ratio",
    "table2_rows", "write_report",
]
