"""The repository stands on its own: a plain clone has every file its tests, docs and
examples need, and no tracked file points outside it."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import numpy as np
import pytest
from tests.helpers import REPO

IMMERSE = REPO / "data" / "immerse"

# A relative path that climbs with "../" (resolved from the file that names it), and the
# names of material that only exists beside a developer's checkout. The patterns are
# assembled from pieces so that this file does not itself name what it looks for.
UP = "." + "./"
RELATIVE = re.compile(r"(?<![A-Za-z0-9_.])((?:" + re.escape(UP) + r")+[A-Za-z0-9_.-][A-Za-z0-9_./-]*)")
SHARED = "sha" + "red"
OUTSIDE = re.compile(re.escape(UP + SHARED) + "|" + re.escape("/" + "work/") + "|"
                     + SHARED + "/(?:MODEL|DESIGN|NOTES|seeds|traces|hooks)")


def tracked_text_files() -> list[Path]:
    names = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True,
                           check=True).stdout.decode().split("\0")
    files = []
    for name in filter(None, names):
        path = REPO / name
        data = path.read_bytes() if path.is_file() else b""
        if b"\0" not in data[:4096]:
            files.append(path)
    return files


def test_no_tracked_file_names_a_path_outside_the_repository():
    files = tracked_text_files()
    assert len(files) > 50            # git ls-files worked: this is a checkout
    bad = []
    for path in files:
        text = path.read_text(encoding="utf-8", errors="replace")
        for lineno, line in enumerate(text.splitlines(), 1):
            where = f"{path.relative_to(REPO)}:{lineno}"
            if OUTSIDE.search(line):
                bad.append(f"{where}: {line.strip()[:120]}")
            # A scenario snippet in the README is written as if in scenarios/.
            base = REPO / "scenarios" if "relative to the scenario file" in line else path.parent
            for rel in RELATIVE.findall(line):
                target = (base / rel).resolve()
                if not target.is_relative_to(REPO):
                    bad.append(f"{where}: {rel} resolves outside the repository")
    assert not bad, "tracked files name paths outside the repository:\n" + "\n".join(bad)


def test_the_check_above_can_fail(tmp_path):
    """The patterns catch what they are meant to (a test that cannot fail checks nothing)."""
    assert OUTSIDE.search(f"see {UP}{SHARED}/MODEL.md") and OUTSIDE.search("/" + "work/main/x")
    escape = UP + UP + "elsewhere"
    assert RELATIVE.findall(f'trace = "{escape}/t.csv"') == [f"{escape}/t.csv"]
    assert not (REPO / "docs" / escape).resolve().is_relative_to(REPO)
    assert RELATIVE.findall(f'trace = "{UP}traces/t.csv"') == [f"{UP}traces/t.csv"]


def test_the_immerse_recordings_ship_with_their_licence_and_readme():
    csvs = sorted(IMMERSE.glob("*.csv"))
    assert [p.name for p in csvs] == sorted(
        [f"los_run{r}_UE_A_5G_drx_rsrp.csv" for r in (0, 1)]
        + [f"pedestrian_track1_run{r}_UE_A_5G_{chain}_rsrp.csv"
           for r in range(5) for chain in ("drx", "prx")])
    licence = (IMMERSE / "LICENSE").read_text()
    assert "Attribution 4.0 International" in licence
    readme = (IMMERSE / "README.md").read_text()
    for needed in ("tudo-cni/immerse_dataset", "Haferkamp", "CC BY 4.0", "1 ms", "8001"):
        assert needed in readme
    for path in csvs:   # the format the README states: one line of 8001 integers (dBm)
        lines = path.read_text().strip().splitlines()
        values = np.array(lines[0].split(","), dtype=int)
        assert len(lines) == 1 and len(values) == 8001 and -140 < values.min() <= values.max() < 0


@pytest.mark.parametrize("doc", ["docs/model.md", "data/immerse/README.md"])
def test_documents_the_code_cites_exist(doc):
    assert (REPO / doc).is_file()
    cited = [p for p in tracked_text_files() if p.suffix == ".py" and doc in p.read_text()]
    assert cited or doc != "docs/model.md"


def test_the_measured_channel_scenario_has_scenario1s_robot_and_people():
    """scenario1_pedestrian.toml says it is Scenario 1 with a measured channel."""
    from orchestrator.scenario import load_dict
    ours, pedestrian = (load_dict(REPO / "scenarios" / f"{n}.toml")
                        for n in ("scenario1", "scenario1_pedestrian"))
    for section in ("robot", "buffer", "base_station", "obstacles", "planner", "safety"):
        assert pedestrian[section] == ours[section], section
