"""Regenerate docs/scenarios.md from the settings' own metadata: python docs/make_scenarios_md.py

The key table is generated so it cannot drift from the code (tests/test_settings.py
checks that every key is documented); the prose around it lives here.
"""

from pathlib import Path

from services.settings import iter_keys

INTRO = """# Scenario files

A scenario file (TOML) is the single source of a run's parameters; `cosim run` records
it in the trace (MCAP metadata `scenario`: the file as written and the resolved
settings). Every key below may be overridden on the command line with
`--set section.key=value` (the value is read as TOML: `1000`, `false`, `[1.0, 2.0]`; a
bare word is a string), an `[[obstacles]]` table by its index
(`--set obstacles.0.noise_std_m=0.05`); `--method`, `--seed` and `--psi-Mbps` are
shortcuts for `planner.method`, `seed` and `buffer.psi_Mbps`.

A file with an unknown key, a wrong type or an out-of-range value is refused before
anything starts: exit code 2 and one message naming the file, the key, the value and what
is allowed.

Defaults are the paper's values; [model.md](model.md) gives every equation and
parameter with its paper reference. Units are in the key names. `scenarios/scenario1.toml`,
`scenarios/scenario2.toml` and `scenarios/scenario2_spread.toml` (Scenario 2's layout until
2026-12-18, kept for the results measured on it) write every model parameter out.

## Interpretation decisions recorded here
- CNR in the dB domain against the noise power in dBm (docs/model.md, "Interpretation decisions").
- Obstacle noise is process noise: p_{k+1} = p_k + v dt + w_k (deviations accumulate).
- The previous rate at step 0 is psi (a 0 start overfills the buffer at psi = 1000 Mbps).
- The mission ends at the first state within `robot.goal_tolerance_m` of the goal, or
  after `max_duration_s`.

## Keys
| key | type | default | meaning |
|---|---|---|---|
"""


def main() -> None:
    rows = []
    for key, type_name, default, doc in iter_keys():
        if isinstance(default, tuple):
            default = list(default)
        shown = "required" if default == "required" else f"`{default!r}`".replace("'", '"')
        if isinstance(default, bool):
            shown = f"`{str(default).lower()}`"
        rows.append(f"| `{key}` | {type_name} | {shown} | {doc.replace('|', chr(92) + '|')} |")
    path = Path(__file__).with_name("scenarios.md")
    path.write_text(INTRO + "\n".join(rows) + "\n")
    print(f"wrote {path} ({len(rows)} keys)")


if __name__ == "__main__":
    main()
