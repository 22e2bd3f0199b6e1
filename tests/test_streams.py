"""Random streams: one named enumeration (toil/streams.py), no two uses sharing a key."""
import re
from pathlib import Path

import numpy as np

from toil.streams import FixedStream, Stream, fixed_rng, key, rng

ROOT = Path(__file__).resolve().parent.parent


def test_no_two_streams_share_a_key():
    seeded = [tuple(key(0, s)) for s in Stream]
    fixed = [(int(s),) for s in FixedStream]
    assert len(set(seeded)) == len(seeded)
    assert len(set(fixed)) == len(fixed)
    # a seeded key has two entries at least, a fixed one one: they never meet
    assert not set(seeded) & set(fixed)


def test_streams_are_the_keys_runs_always_used():
    # the values are what results were produced with: changing one changes every published row
    assert key(7, Stream.TEST, 3) == [7, 2, 3]
    assert rng(1, Stream.TRAIN).random() == np.random.default_rng([1, 0]).random()
    assert fixed_rng(FixedStream.PROBE_STATES).random() == np.random.default_rng(12345).random()
    assert rng(1, Stream.TEST_DISTURBANCE, 2).random() != rng(1, Stream.TEST_DISTURBANCE, 3).random()


def test_nothing_draws_around_the_named_streams():
    """toil/ and scripts/ seed generators only through toil.streams (domains keep their own)."""
    call = re.compile(r"default_rng\(")
    offenders = []
    for path in sorted([*(ROOT / "toil").rglob("*.py"), *(ROOT / "scripts").glob("*.py")]):
        if path.name == "streams.py":
            continue
        for n, line in enumerate(path.read_text().splitlines(), 1):
            code = line.split("#", 1)[0]
            if call.search(code) and "`" not in code:
                offenders.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()}")
    assert not offenders, "seed through toil.streams instead:\n" + "\n".join(offenders)
