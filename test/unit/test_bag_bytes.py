"""The bag bytes are pinned: the current code rewrites the golden bags of test/data/ exactly.

A change that alters a bag (a new metadata key, another chunking) fails here on purpose. If the
change is intended, regenerate the golden files deliberately, and say so in the commit:
``.venv/bin/python test/unit/golden_bags.py --write``.
"""

from __future__ import annotations

import pytest
from golden_bags import DATA, NAMES, RUNS, write_golden


def _attachment(data: bytes, name: bytes) -> bytes:
    """The bytes of the attachment ``name`` (its record runs to the next record)."""
    at = data.index(name)
    return data[at : at + 4096]


@pytest.mark.parametrize("name", NAMES)
def test_current_code_rewrites_the_golden_bag_byte_for_byte(name, tmp_path):
    golden = (DATA / f"{name}.mcap").read_bytes()
    fresh_path = tmp_path / f"{name}.mcap"
    write_golden(name, fresh_path)
    fresh = fresh_path.read_bytes()
    if name in RUNS and _attachment(fresh, b"design.json") != _attachment(golden, b"design.json"):
        # the Riccati solution differs in its last bits on this machine's LAPACK: the run
        # differs before the bag code is reached, so the bytes say nothing about the bag code
        pytest.skip(f"{name}: this platform's design differs from the golden one")
    assert len(fresh) == len(golden), f"{name}: {len(fresh)} bytes, golden {len(golden)}"
    first = next((i for i, (a, b) in enumerate(zip(fresh, golden, strict=True)) if a != b), None)
    assert first is None, f"{name}: first differing byte at offset {first}"
