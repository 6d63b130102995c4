"""docs/interfaces.md names every key, message and field, and its generated tables are current."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from interfaces import docs, keys
from interfaces.messages import MESSAGES, TrajectorySegment

ROOT = Path(__file__).resolve().parents[2]
DOC = ROOT / "docs" / "interfaces.md"


def test_doc_mentions_every_key_message_and_field() -> None:
    text = DOC.read_text()
    for topic in keys.TOPICS:
        assert f"`{topic.key}`" in text, topic.key
    assert keys.ALIVE in text
    for cls in (*MESSAGES, TrajectorySegment):
        assert f"#### {cls.__name__}" in text, cls.__name__
        for f in cls.FIELDS:
            assert f"`{f.name}`" in text, f"{cls.__name__}.{f.name}"


def test_generated_tables_are_up_to_date() -> None:
    assert docs.generated_part(DOC.read_text()) == docs.render(), (
        "docs/interfaces.md is stale: run  python -m interfaces.docs --write docs/interfaces.md")


def test_interfaces_import_no_zenoh() -> None:
    code = ("import sys, interfaces, interfaces.docs, interfaces.trajectory; "
            "sys.exit('zenoh' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=False).returncode == 0
