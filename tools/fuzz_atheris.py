"""Coverage-guided fuzzing (atheris / libFuzzer) of the raw-byte receive paths.

    .venv/bin/python tools/fuzz_atheris.py connection -atheris_runs=200000 -seed=1 -max_len=600
    .venv/bin/python tools/fuzz_atheris.py plant -atheris_runs=20000 -seed=1 -max_len=600

``connection``: the bytes are split into chunks and fed to a MavConnection as datagrams and
as a stream; every byte must be accounted for (delivered, discarded or pending) and every
delivered frame must decode again on its own. ``plant``: the bytes arrive on the GCS link of
a PlantProcess (memory transport) and one control step runs; the actuator command and the
vehicle state are checked as in tests/fuzzutil.py. Seed inputs are pymavlink-packed frames,
so the fuzzer starts from valid MAVLink and mutates it. A failed check or an exception stops
the run with the input saved (libFuzzer's crash-* file). The corpus grows in runs/fuzz/
(git-ignored). Needs ``pip install atheris``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import atheris

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

with atheris.instrument_imports(include=["mavlink_bridge", "sitl_plant", "companion"]):
    from fuzzutil import INTERESTING, PlantRig, messages, pack

    from mavlink_bridge.connection import MavConnection
    from mavlink_bridge.transport import MemoryTransport

runs = {"n": 0}


def _connection_target(data: bytes) -> None:
    runs["n"] += 1
    conn = MavConnection(MemoryTransport.pair()[0], system_id=1, component_id=1,
                         accept_unknown=bool(data[:1]) and data[0] & 1 == 1)
    got = conn.feed(data)
    step = 1 + (data[-1] % 64 if data else 0)
    for k in range(0, len(data), step):
        got += conn.feed(data[k:k + step], "stream", datagram=False)
    total = 2 * len(data)
    accounted = sum(len(r.raw) for r in got) + conn.stats.bytes_discarded + conn.pending_bytes()
    assert accounted == total, (accounted, total)
    for r in got:
        again = MavConnection(MemoryTransport.pair()[0], system_id=1, component_id=1,
                              accept_unknown=True)
        assert [x.name for x in again.feed(r.raw)] == [r.name]


_rig: dict[str, object] = {}


def _plant_target(data: bytes) -> None:
    runs["n"] += 1
    r = _rig.get("r")
    if r is None:
        r = _rig["r"] = PlantRig()
    r.gcs.transport.send(data)  # type: ignore[attr-defined]
    r.step(1)  # type: ignore[attr-defined]


def _seeds(directory: Path) -> None:
    """pymavlink-packed frames of the messages the plant acts on, as the starting corpus."""
    from hypothesis import HealthCheck, given, settings

    directory.mkdir(parents=True, exist_ok=True)
    out: list[bytes] = []

    @settings(derandomize=True, max_examples=len(INTERESTING) * 4, database=None,
              suppress_health_check=list(HealthCheck))
    @given(messages(classes=INTERESTING))
    def draw(msg: object) -> None:
        out.append(pack(msg, 255, 190, len(out) & 0xFF))

    draw()
    for k, raw in enumerate(out):
        (directory / f"seed{k:03d}").write_bytes(raw)


def main() -> None:
    if len(sys.argv) < 2 or sys.argv[1] not in ("connection", "plant"):
        print(__doc__)
        sys.exit(2)
    target = sys.argv.pop(1)
    corpus = ROOT / "runs" / "fuzz" / f"corpus-{target}"  # runs/ is git-ignored
    if not corpus.exists():
        _seeds(corpus)
    args = [sys.argv[0], *sys.argv[1:], str(corpus)]
    atheris.Setup(args, _connection_target if target == "connection" else _plant_target)
    try:
        atheris.Fuzz()
    finally:
        print(f"{target}: {runs['n']} inputs", file=sys.stderr)


if __name__ == "__main__":
    main()
