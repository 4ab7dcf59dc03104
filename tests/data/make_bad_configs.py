"""Regenerate the corpus of broken robot.yaml files in ``tests/data/bad_configs/``.

    python3 tests/data/make_bad_configs.py

Each file is the shipped ``config/robot.yaml`` with one thing broken, and starts
with ``# expect: <what the message must name> | <what it must say>``; the test
``tests/test_bad_configs.py`` runs ``athena-hil check-config`` on each.  The
expectations are written here from the construction of each file (which key was
broken and how), not copied from the validator's output.  The one file that
cannot carry a comment (the empty file) is named ``empty.yaml`` and the test
knows its expectation.

The corpus covers: every number of the shipped file (scalars, list elements,
the drives.axes entries) given text, NaN, +inf and -inf; every list shortened
and lengthened; every section missing or not a mapping; YAML syntax errors with
their line and column; a file that is empty, only comments, a list, not UTF-8; the
drives' EDS, SDO writes, PDO layouts and identity, and the bus section.
"""

from __future__ import annotations

import math
import re
import shutil
from pathlib import Path

import yaml

HERE = Path(__file__).resolve().parent
SHIPPED = HERE.parent.parent / "config" / "robot.yaml"
OUT = HERE / "bad_configs"

# Sections a robot.yaml must have; box_mm is optional and so not in this list.
SECTIONS = ("geometry", "kinematics", "kinematics.working_mode", "timing", "command",
            "command.twist", "initial_tip_mm", "limits", "limits.joints", "limits.workspace",
            "watchdog", "loop", "loop.realtime", "drives", "drives.axes", "bus", "simulator")
# Lists whose length is the number of command.breakpoints (checked against it).
PER_BREAKPOINT = ("command.levels_mm_s", "command.a_max_mm_s2", "command.twist.levels_rad_s",
                  "command.twist.a_max_rad_s2")
FIXED_LENGTH = {"initial_tip_mm": 3, "limits.workspace.cone_axis": 3, "drives.axes": 4}


def key_text(path: tuple) -> str:
    """A key path as the validator names it: dotted, list indices in brackets."""
    out = ""
    for part in path:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else part)
    return out


def file_stem(path: tuple) -> str:
    return re.sub(r"[^A-Za-z0-9_.]+", "_", key_text(path)).strip("_")


def leaves(node, path=()):
    """(path, value) of every number (not bool) in the document."""
    if isinstance(node, dict):
        for k, v in node.items():
            yield from leaves(v, path + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from leaves(v, path + (i,))
    elif isinstance(node, (int, float)) and not isinstance(node, bool):
        yield path, node


def lists(node, path=()):
    """(path, value) of every list in the document."""
    if isinstance(node, dict):
        for k, v in node.items():
            yield from lists(v, path + (k,))
    elif isinstance(node, list):
        yield path, node
        for i, v in enumerate(node):
            yield from lists(v, path + (i,))


def get(data, path):
    for part in path:
        data = data[part]
    return data


def edited(data, path, value=None, delete=False):
    copy = yaml.safe_load(yaml.safe_dump(data, sort_keys=False))
    parent = get(copy, path[:-1])
    if delete:
        del parent[path[-1]]
    else:
        parent[path[-1]] = value
    return copy


class Corpus:
    def __init__(self):
        self.names: set[str] = set()

    def write(self, name: str, key: str, says: str, body: bytes | str) -> None:
        assert name not in self.names, name
        self.names.add(name)
        assert "|" not in key and "\n" not in key + says
        head = f"# expect: {key} | {says}\n".encode()
        (OUT / f"{name}.yaml").write_bytes(head + (body.encode() if isinstance(body, str) else body))

    def document(self, name: str, key: str, says: str, data) -> None:
        self.write(name, key, says, yaml.safe_dump(data, sort_keys=False, default_flow_style=None))


def text_edit(text: str, old: str, new: str) -> tuple[str, int]:
    """``text`` with the one line ``old`` replaced by ``new``; returns it and the 1-based line
    number (of the corpus file, whose first line is the expect comment)."""
    lines = text.split("\n")
    hits = [i for i, line in enumerate(lines) if line.startswith(old)]
    assert len(hits) == 1, old
    i = hits[0]
    lines[i] = new + lines[i][len(old):]
    return "\n".join(lines), i + 2


def _drive_cases():
    """(name, path edited, its new value, the key named, what the message says)."""
    axes = ("drives", "axes")
    feedback = [0x6041, 0x6064]
    command = [0x6040, 0x607A]
    return [
        ("eds_not_found", axes + (0, "eds"), "no_such_drive.eds", "drives.axes[0].eds", "not found"),
        ("sdo_unknown_object", axes + (1, "sdo"), [{"index": 0x2999, "subindex": 0, "value": 1}],
         "drives.axes[1].sdo[0].index", "an object of the axis's EDS"),
        ("sdo_read_only", axes + (1, "sdo"), [{"index": 0x6041, "subindex": 0, "value": 1}],
         "drives.axes[1].sdo[0].index", "a writable object"),
        ("sdo_out_of_range", axes + (1, "sdo"), [{"index": 0x6060, "subindex": 0, "value": 300}],
         "drives.axes[1].sdo[0].value", "in -128..127"),
        ("pdo_not_mappable", axes + (2, "pdo"), {"rpdo1": command, "tpdo1": feedback + [0x6065]},
         "drives.axes[2].pdo.tpdo1[2]", "mappable into a TPDO"),
        ("pdo_over_64_bits", axes + (2, "pdo"), {"rpdo1": command, "tpdo1": feedback + [0x606C]},
         "drives.axes[2].pdo.tpdo1", "at most 64 bits"),
        ("pdo_command_split", axes + (3, "pdo"), {"rpdo1": [0x6040], "rpdo2": [0x607A], "tpdo1": feedback},
         "drives.axes[3].pdo", "in the same PDO"),
        ("pdo_no_position_actual", axes + (3, "pdo"), {"rpdo1": command, "tpdo1": [0x6041]},
         "drives.axes[3].pdo", "0x6064 mapped into a TPDO"),
        ("identity_incomplete", axes + (0, "identity"), {"vendor_id": 1},
         "drives.axes[0].identity.product_code", "is missing"),
    ]


def main() -> None:
    if OUT.exists():
        shutil.rmtree(OUT)
    OUT.mkdir()
    text = SHIPPED.read_text()
    data = yaml.safe_load(text)
    c = Corpus()

    # -- every number: text, NaN, inf, -inf
    for path, value in leaves(data):
        key, stem = key_text(path), file_stem(path)
        integer = isinstance(value, int)
        c.document(f"string__{stem}", key, "an integer" if integer else "a number",
                   edited(data, path, "12 mm"))
        for tag, bad in (("nan", math.nan), ("inf", math.inf), ("neginf", -math.inf)):
            c.document(f"{tag}__{stem}", key,
                       "an integer" if integer else "a finite number (not NaN or inf)",
                       edited(data, path, bad))

    # -- every list shortened and lengthened (and a scalar where a list belongs)
    for path, value in lists(data):
        key, stem = key_text(path), file_stem(path)
        if key == "loop.realtime.cpu_affinity":
            c.document(f"list_text__{stem}", key, "a list of CPU numbers",
                       edited(data, path, ["3", "fast"]))
            c.document(f"list_scalar__{stem}", key, "a list of CPU numbers",
                       edited(data, path, 3))
            continue
        n = len(value)
        shorter, longer = value[:-1], value + [value[-1]]
        if key == "command.breakpoints":
            # its length is free; the per-level lists must then follow it
            longer = value + [0.9]
            for tag, bp in (("shortened", shorter), ("lengthened", longer)):
                c.document(f"list_{tag}__{stem}", "command.levels_mm_s",
                           f"a list of exactly {len(bp)} numbers, one per entry of command.breakpoints",
                           edited(data, path, bp))
            c.document(f"list_empty__{stem}", key, "at least one breakpoint", edited(data, path, []))
            continue
        if key in PER_BREAKPOINT:
            says = f"a list of exactly {n} numbers, one per entry of command.breakpoints"
        elif key == "drives.axes":
            says = "a list of exactly 4 axes"
        else:
            n = FIXED_LENGTH.get(key, n)
            says = f"a list of exactly {n} numbers"
        c.document(f"list_shortened__{stem}", key, says, edited(data, path, shorter))
        c.document(f"list_lengthened__{stem}", key, says, edited(data, path, longer))
        if key != "drives.axes":
            c.document(f"list_scalar__{stem}", key, "a list of", edited(data, path, value[0]))

    # -- sections missing, or not a mapping
    for dotted in SECTIONS:
        path = tuple(dotted.split("."))
        c.document(f"missing__{dotted}", dotted, "is missing", edited(data, path, delete=True))
        if isinstance(get(data, path), dict):
            c.document(f"not_a_section__{dotted}", dotted, "a mapping (section)",
                       edited(data, path, 5))
    c.document("unknown_key__geometry.l5_mm", "geometry.l5_mm", "expected one of the known keys here",
               edited(data, ("geometry", "l5_mm"), 50.0))
    c.document("unknown_key__top_level", "watchdgo", "expected one of the known keys here",
               edited(data, ("watchdgo",), {"det_warn": 0.05}))

    # -- numbers YAML reads as text
    c.document("text_number__exponent_without_dot", "kinematics.fk_tolerance_mm", "1.0e-3 not 1e-3",
               edited(data, ("kinematics", "fk_tolerance_mm"), "1e-10"))
    c.document("text_number__quoted", "timing.setpoint_period_s", "without quotes",
               edited(data, ("timing", "setpoint_period_s"), "0.01"))

    # -- YAML syntax errors, on the shipped text (comments kept): line and column
    def syntax(name: str, old: str, new: str, where_col, says: str) -> None:
        body, line = text_edit(text, old, new)
        col = where_col(new) if callable(where_col) else where_col
        c.write(f"syntax__{name}", f"line {line}, column {col}", says, body)

    syntax("unclosed_bracket", "  breakpoints: [0.1, 0.6]", "  breakpoints: [0.1, 0.6",
           lambda s: s.index("[") + 1, "a flow sequence")
    syntax("unclosed_brace", "    - {name: q4, node_id: 4, counts_per_unit: 100000.0, sign: 1, offset_counts: 0, homing: {method: 37, offset: 0.0, timeout_s: 2.0}}",
           "    - {name: q4, node_id: 4, counts_per_unit: 100000.0, sign: 1, offset_counts: 0, homing: {method: 37, offset: 0.0, timeout_s: 2.0}",
           lambda s: s.index("{") + 1, "a flow mapping")
    # one space too many: "l2_mm:" becomes a continuation of l1's value, its colon illegal
    syntax("bad_indentation", "  l2_mm: 150.0", "   l2_mm: 150.0",
           lambda s: s.index(":") + 1, "mapping values are not allowed here")
    syntax("tab_indentation", "  l0_mm: 300.0", "\tl0_mm: 300.0", 1, "not tabs")
    syntax("duplicate_colon", "  l3_mm: 170.0", "  l3_mm: 170.0: 5",
           lambda s: s.rindex(":") + 1, "mapping values are not allowed here")
    syntax("unclosed_quote", "  channel: can0", "  channel: 'can0",
           lambda s: s.index("'") + 1, "a quoted scalar")
    body, line = text_edit(text, "  det_stop: ", "  det_stop: 0.01\n  det_stop: ")
    c.write("syntax__duplicate_key", f"line {line + 1}, column 3", "key 'det_stop' given twice", body)
    body, line = text_edit(text, "  L_mm: 400.0", "  L_mm: 400.0\x00")
    c.write("syntax__nul_byte", f"line {line}, column {len('  L_mm: 400.0') + 1}",
            "control characters", body)

    # -- the drives' EDS, SDO writes, PDO layouts and identity; the bus
    for name, edit_path, value, key, says in _drive_cases():
        c.document(f"drives__{name}", key, says, edited(data, edit_path, value))
    c.document("bus__interface_missing", "bus.interface", "is missing",
               edited(data, ("bus", "interface"), delete=True))
    c.document("bus__channel_list", "bus.channel", "a channel name or number",
               edited(data, ("bus", "channel"), ["can0", "can1"]))

    # -- whole-file problems
    (OUT / "empty.yaml").write_bytes(b"")
    c.write("only_comments", "top level", "found nothing (null)",
            "# a robot.yaml whose content was lost\n# geometry:\n#   l0_mm: 300.0\n")
    c.write("a_list", "top level", "a mapping of sections", "- geometry\n- timing\n")
    c.write("a_scalar", "top level", "a mapping of sections", "robot\n")
    body, line = text_edit(text, "geometry:", "geometry:")
    latin1 = body.replace("# the paper's Section 4", "# the paper's Section 4 (caf\xe9)").encode("latin-1")
    column = len("geometry:                  # the paper's Section 4 (caf") + 1
    c.write("not_utf8", f"byte 0xe9 at line {line}, column {column}",
            "expected a UTF-8", latin1)
    print(f"{len(c.names) + 1} files in {OUT}")


if __name__ == "__main__":
    main()
