"""Property-based (hypothesis): any YAML document, and any bytes in a config file, give a
mapping or a ConfigError naming the file; never another exception or a hang."""

from __future__ import annotations

import tempfile
from pathlib import Path

import yaml
from hypothesis import example, given, settings
from hypothesis import strategies as st

from hil.config.loader import compose_service_config, read_yaml
from hil.errors import ConfigError

_scalars = st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=20)
_docs = st.recursive(
    _scalars,
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=10), kids, max_size=4),
    max_leaves=30,
)
_yaml_bits = st.sampled_from(
    [
        "a:",
        " ",
        "\n",
        "- ",
        "&x ",
        "*x",
        "<<: ",
        "!!python/name:os.system",
        "[",
        "]",
        "{",
        "}",
        ":",
        "? ",
        "'",
        '"',
        "\t",
        "9" * 50,
        "!!binary ",
        "%YAML 1.1\n",
        "---\n",
        "...\n",
        "\xff",
        "é",
        "\\",
        "#",
        "|",
        ">",
    ]
)


def _check(path: Path) -> None:
    try:
        doc = read_yaml(path)
    except ConfigError as err:
        assert str(path) in str(err)
        return
    assert isinstance(doc, dict)
    try:
        compose_service_config(doc, source=str(path))
    except ConfigError:
        pass


@settings(max_examples=300, deadline=None)
@given(
    st.binary(max_size=600)
    | st.lists(_yaml_bits, max_size=60).map(lambda xs: "".join(xs).encode("utf-8", "surrogatepass"))
)
@example(b"(:\n?")  # found by this test: keys None and "(" made the unknown-section message's sort raise
def test_any_bytes_in_a_config_file(data: bytes) -> None:
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "fuzz.yaml"
        p.write_bytes(data)
        _check(p)


@settings(max_examples=150, deadline=None)
@given(_docs)
def test_any_yaml_document(doc: object) -> None:
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "doc.yaml"
        p.write_text(yaml.safe_dump(doc), encoding="utf-8")
        _check(p)
        if isinstance(doc, dict):
            assert read_yaml(p) == doc  # a plain document round-trips unchanged
