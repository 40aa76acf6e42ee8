"""Text tables and number formatting shared by the studies and the command line."""
from __future__ import annotations


def fmt(x, spec: str = ".4g") -> str:
    """A number for a table: floats with ``spec``, None as '-', anything else as str."""
    if x is None:
        return "-"
    return format(x, spec) if isinstance(x, float) else str(x)


def scenario_table(mets: dict) -> str:
    lines = [f"   {'controller':14s} {'levitated':>9s} {'oscill.':>7s} {'overshoot%':>10s} {'rise s':>7s} "
             f"{'settle s':>8s} {'IAE':>9s} {'max|dev| mm':>11s} {'peak|r|':>9s}  switches at (s)"]
    for c, m in mets.items():
        lines.append(f"   {c:14s} {str(m['levitated']):>9s} {str(m['oscillating']):>7s} {fmt(m['overshoot_pct']):>10s} "
                     f"{fmt(m['rise_time_s']):>7s} {fmt(m['settling_time_s']):>8s} {m['iae']:9.3e} "
                     f"{m['max_abs_deviation_m'] * 1e3:11.3f} {m['peak_abs_r']:9.2e}  {[round(t, 4) for t in m['switch_times_s'][:4]]}")
    return "\n".join(lines)


def write_study(out, name: str, res: dict, lines: list[str]) -> None:
    """``out/NAME.json`` (the results) and ``out/NAME.md`` (the table)."""
    import json
    from pathlib import Path

    Path(out, f"{name}.json").write_text(json.dumps(res, indent=2))
    Path(out, f"{name}.md").write_text("\n".join(lines) + "\n")
