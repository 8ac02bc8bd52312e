"""What the tests share: the harness (runs, processes, the CLI), reading logs back, the
reception oracle, a rig client speaking the protocol, the CRC reference, and where things
are (:data:`REPO`, :data:`DATA`)."""

from pathlib import Path

#: The repository's root.
REPO = Path(__file__).resolve().parents[2]
#: The tests' data files.
DATA = REPO / "tests" / "data"
