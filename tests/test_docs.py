"""The documentation covers the code: every scenario key, and one specification.

``docs/scenarios.md`` must document every key of the scenario schema in the section of
its table, and every citation of the specification must point at ``docs/equations.md``
and at a section that exists there.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from formsim.scenario.schema import GENERATOR_KEYS, SCHEMA

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS_MD = ROOT / "docs" / "scenarios.md"
EQUATIONS_MD = ROOT / "docs" / "equations.md"
TEXT_SUFFIXES = {".py", ".md", ".toml", ".txt", ".rst"}


def _sections(text: str) -> dict[str, str]:
    """Heading line -> its text, up to the next heading of the same or a higher level."""
    lines = text.splitlines()
    heads = [(k, len(m.group(1))) for k, ln in enumerate(lines) if (m := re.match(r"(#+) ", ln))]
    out = {}
    for idx, (k, level) in enumerate(heads):
        end = next((k2 for k2, lv2 in heads[idx + 1 :] if lv2 <= level), len(lines))
        out[lines[k]] = "\n".join(lines[k + 1 : end])
    return out


def _tables(schema: dict, prefix: str = ""):
    """``(table path, its keys)`` for every table of the schema, recursively."""
    leaves = []
    for key, sub in schema.items():
        if isinstance(sub, dict):
            yield from _tables(sub, f"{prefix}{key}.")
        elif isinstance(sub, list):
            yield from _tables(sub[0], f"{prefix}{key}[].")
        else:
            leaves.append(key)
    yield prefix.rstrip("."), leaves


def _schema_cases():
    cases = [(table, key) for table, keys in _tables(SCHEMA) for key in keys]
    cases += [("agents.positions", key) for key in GENERATOR_KEYS]
    return cases


def _section_for(table: str, sections: dict[str, str]) -> str:
    if table == "":
        want = ("Top level",)
    elif table == "agents.positions":  # the generator tables
        want = ("Generators",)
    elif table.endswith("[]"):
        want = (f"`[[{table[:-2]}]]`",)
    else:
        want = (f"`[{table}]`",)
    found = [body for head, body in sections.items() if any(w in head for w in want)]
    assert len(found) == 1, f"docs/scenarios.md needs exactly one heading with {want[0]}"
    return found[0]


@pytest.mark.parametrize(
    "table, key", _schema_cases(), ids=[f"{t or 'top'}:{k}" for t, k in _schema_cases()]
)
def test_every_schema_key_is_documented_in_its_section(table, key):
    sections = _sections(SCENARIOS_MD.read_text("utf-8"))
    body = _section_for(table, sections)
    # A documented key is a table row that names it in backticks: "| `key` |" or
    # "| `rtol`, `atol` |".
    rows = [ln for ln in body.splitlines() if ln.startswith("|")]
    first_cells = [ln.split("|")[1] for ln in rows]
    assert any(f"`{key}`" in cell for cell in first_cells), (
        f"docs/scenarios.md: key {key!r} of [{table or 'top level'}] has no table row"
    )


def test_schema_walk_reaches_the_protocol_subtables():
    tables = dict(_tables(SCHEMA))
    for sub in ("protocol.linear-consensus", "protocol.olfati-saber", "protocol.cbf"):
        assert tables[sub], sub
    assert "u_max" in tables["actuator"] and "center" in tables["obstacles[]"]


def _project_text_files():
    files = [ROOT / "README.md"]
    for top in ("src", "docs"):
        files += sorted(p for p in (ROOT / top).rglob("*") if p.suffix in TEXT_SUFFIXES)
    return files


def test_nothing_cites_the_missing_specification_file():
    offenders = []
    for path in _project_text_files():
        for n, line in enumerate(path.read_text("utf-8").splitlines(), 1):
            if "EQUATIONS.md" in line:
                offenders.append(f"{path.relative_to(ROOT)}:{n}")
    assert not offenders, "cite docs/equations.md instead: " + ", ".join(offenders)


def test_every_section_citation_exists_in_equations_md():
    numbered = {
        m.group(1)
        for ln in EQUATIONS_MD.read_text("utf-8").splitlines()
        if (m := re.match(r"#{2,3} (\d+(?:\.\d+)?)\. ", ln))
    }
    assert {str(k) for k in range(1, 18)} <= numbered
    cited = []
    for path in _project_text_files():
        text = path.read_text("utf-8")
        for m in re.finditer(r"equations\.md`?\)? §(\d+(?:\.\d+)?)(?:[–-](\d+))?", text):
            cited += [(path, s) for s in m.groups() if s is not None]
    assert cited, "no citation of docs/equations.md by section was found"
    missing = [f"{p.relative_to(ROOT)}: §{s}" for p, s in cited if s not in numbered]
    assert not missing, "cited sections missing from docs/equations.md: " + ", ".join(missing)
