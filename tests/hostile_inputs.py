"""A corpus of hostile and broken trace files (issue 12), shared by tests and the benchmark.

:func:`crafted` writes the hand-made cases (every one the issue names, and more);
:func:`mutated` writes seeded random mutations of the shipped samples. Each case is
(name, path, load_trace keyword options). Special files (FIFO, links to devices) are
made only where the platform has them.
"""

from __future__ import annotations

import io
import os
import random
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = sorted((ROOT / "sample_data").glob("*.csv"))
SAMPLE = ROOT / "sample_data" / "ciliary_beat.csv"
ANGLES = ROOT / "sample_data" / "hidden_1.csv"


@dataclass
class Case:
    name: str
    path: Path
    options: dict = field(default_factory=dict)


def _xy_text(k: int) -> str:
    rows = "\n".join(f"{i}\t{10 + i + k * 0.1:.3f}\t{20 + 2 * i:.3f}" for i in range(8))
    return " \tX\tY\n" + rows + "\n"


def _zip(path: Path, members: dict[str, bytes], *, method: int = zipfile.ZIP_DEFLATED) -> Path:
    with zipfile.ZipFile(path, "w", compression=method) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return path


def _frames_only(sample: bytes) -> bytes:
    """The sample with its time column dropped, so frame numbers and fps decide the time."""
    out = []
    for line in sample.split(b"\n"):
        if line and not line.startswith(b"#"):
            line = line.split(b",", 1)[1]
        out.append(line)
    return b"\n".join(out)


def near_limits_long_text(frames: int = 19_990) -> str:
    """A long CSV just under the line and frame caps: 10 points a frame (about 5 MB)."""
    return "time,point,x,y\n" + "".join(
        f"{f * 1e-3:.3f},{p},{p * 0.1 + 1e-4 * (f % 40):.4f},{p * 0.5:.4f}\n" for f in range(frames) for p in range(10)
    )


def near_limits_wide_text(rows: int = 1500) -> str:
    """An angle table just under the column cap: 999 angles (about 9 MB at 1500 rows)."""
    return "time," + ",".join(f"phi_{i}" for i in range(1, 1000)) + "\n" + "".join(
        f"{t * 1e-3:.3f}," + ",".join(f"{0.001 * ((i + t) % 50):.3f}" for i in range(999)) + "\n"
        for t in range(rows)
    )


def crafted(root: Path) -> list[Case]:
    """The hand-made cases: every problem issue 12 lists, and their relatives."""
    root.mkdir(parents=True, exist_ok=True)
    sample = SAMPLE.read_bytes()
    angles = ANGLES.read_bytes()
    angle_lines = angles.decode().splitlines()
    cases: list[Case] = []

    def add(name: str, data: bytes | str, suffix: str = ".csv", **options) -> None:
        p = root / f"{name}{suffix}"
        p.write_bytes(data.encode() if isinstance(data, str) else data)
        cases.append(Case(name, p, options))

    # --- the issue's tracebacks
    add("dup_phi_columns", angles.replace(b"phi_3", b"phi_2", 1))
    add("dup_x_column", sample.replace(b"point,x,y", b"point,x,x", 1))
    for v in ("nan", "inf", "-inf", "1e400", "abc", "0x10"):
        add(f"wall_angle_{v}", sample.replace(b"# wall_angle: 0", f"# wall_angle: {v}".encode(), 1))
    good_zip = {f"f{k}.txt": _xy_text(k).encode() for k in range(6)}
    zp = _zip(root / "good_frames.zip", good_zip)
    raw = bytearray(zp.read_bytes())
    start = raw.index(b"PK\x03\x04") + 30 + len("f0.txt")
    for i in range(start, start + 20):
        raw[i] ^= 0x5A
    add("zip_corrupt_deflate", bytes(raw), ".zip", fps=100.0)
    # --- unbounded reads
    specials = {"dev_zero": "/dev/zero", "dev_urandom": "/dev/urandom", "dev_null": "/dev/null"}
    for name, target in specials.items():
        if os.path.exists(target):
            link = root / f"{name}.csv"
            if not link.exists():
                link.symlink_to(target)
            cases.append(Case(f"symlink_{name}", link))
    if hasattr(os, "mkfifo"):
        fifo = root / "fifo.csv"
        if not fifo.exists():
            os.mkfifo(fifo)
        cases.append(Case("fifo_no_writer", fifo))
        folder = root / "folder_with_fifo"
        folder.mkdir(exist_ok=True)
        for k in range(3):
            (folder / f"f{k}.txt").write_text(_xy_text(k))
        if not (folder / "f9.txt").exists():
            os.mkfifo(folder / "f9.txt")
        cases.append(Case("folder_with_fifo", folder, {"fps": 100.0}))
    # --- cost out of proportion
    header = ",".join(f"c{i}" for i in range(1_000_000))
    add("million_columns", header + "\n" + ",".join("1" * 1 for _ in range(200)) + "\n")
    add("long_line", "time,point,x,y\n" + "1" * 5_000_000 + "\n")
    add("many_lines", "time,point,x,y\n" + "0,0,0,0\n" * 250_000)
    add("many_frames", "time,point,x,y\n" + "".join(f"{t},{p},{p},{p}\n" for t in range(60_000) for p in (0,)))
    add("many_points_one_frame", "time,point,x,y\n" + "".join(f"0,{p},{p * 1e-3},{p * 1e-3}\n" for p in range(20_000)))
    # Just under the caps: the most work a file may still make (about 5 and 9 MB).
    add("near_limits_long", near_limits_long_text())
    add("near_limits_wide", near_limits_wide_text())
    bomb = {"f0.txt": b"0\t0\n" * 20_000_000, "f1.txt": b"x", "f2.txt": b"y"}
    _zip(root / "zip_bomb.zip", bomb)
    cases.append(Case("zip_bomb", root / "zip_bomb.zip", {"fps": 100.0}))
    many = {f"f{k}.txt": b"0\t0\n1\t1\n2\t2\n" for k in range(60_000)}
    _zip(root / "zip_many_members.zip", many, method=zipfile.ZIP_STORED)
    cases.append(Case("zip_many_members", root / "zip_many_members.zip", {"fps": 100.0}))
    # --- values accepted silently before
    for v in ("-1000", "0", "nan", "inf", "1e-320", "-0"):
        add(f"fps_directive_{v}", f"# fps: {v}\n".encode() + _frames_only(sample))
    add("one_rod_table", "time,phi_1\n" + "\n".join(f"{t * 0.001},{0.1 * (t % 7)}" for t in range(60)) + "\n")
    add("truncated_18_rows", "\n".join(angle_lines[:19]) + "\n")
    # --- misleading messages
    add("utf32_bom", sample.decode("utf-8").encode("utf-32"))
    add("utf32_no_bom", sample.decode("utf-8").encode("utf-32-le"))
    add("utf16_bom", sample.decode("utf-8").encode("utf-16"))
    zraw = (root / "good_frames.zip").read_bytes()
    add("zip_truncated_half", zraw[: len(zraw) // 2], ".zip", fps=100.0)
    add("zip_truncated_tail", zraw[:-10], ".zip", fps=100.0)
    # --- classic broken files
    add("empty", b"")
    add("whitespace", b"  \n\t\n")
    add("comments_only", b"# nothing\n# here\n")
    add("header_only", b"time,point,x,y\n")
    add("png", b"\x89PNG\r\n\x1a\n" + os.urandom(2000), ".png")
    add("pdf", b"%PDF-1.4\n" + os.urandom(2000), ".pdf")
    add("random_bytes", random.Random(1).randbytes(50_000), ".bin")
    add("nul_bytes", b"time,point,x,y\n\x00\x00\x00\n")
    add("semicolons", sample.replace(b",", b";"))
    add("decimal_commas", b"time\tpoint\tx\ty\n0\t0\t1,5\t2,5\n")
    add("single_column", b"hello\nworld\n")
    add("nan_coordinates", sample.replace(b"\n0.000000,0,1,0.0985", b"\n0.000000,0,1,nan", 1))
    add("huge_coordinate", sample.replace(b"\n0.000000,0,1,0.0985", b"\n0.000000,0,1,1e300", 1))
    add("two_point_frame", b"time,point,x,y\n0,0,0,0\n0,1,1,1\n1,0,0,0\n1,1,1,1\n2,0,0,0\n2,1,1,1\n")
    add(
        "no_base_point",
        b"time,point,x,y\n" + b"".join(f"{t},{p},{p},{t}\n".encode() for t in range(4) for p in (1, 2, 3)),
    )
    add("duplicate_time", b"time,phi_1,phi_2\n0,0.1,0.2\n0,0.1,0.2\n1,0.3,0.4\n2,0.1,0.1\n")
    add("time_backwards", b"time,phi_1,phi_2\n0,0.1,0.2\n2,0.1,0.2\n1,0.3,0.4\n3,0.1,0.1\n")
    add("negative_point", b"time,point,x,y\n0,-1,0,0\n0,0,1,1\n0,1,2,2\n")
    add(
        "degrees_table",
        "time,phi_1,phi_2\n" + "\n".join(f"{t * 0.01},{30 * (t % 5)},{40 * (t % 5)}" for t in range(30)) + "\n",
    )
    add(
        "coincident_points",
        b"time,point,x,y\n" + b"".join(f"{t},{p},1,1\n".encode() for t in range(5) for p in range(4)),
    )
    add("constant_angles", b"time,phi_1,phi_2\n0,0,0\n0.001,0,0\n0.002,0,0\n0.003,0,0\n")
    add("phi_gap", b"time,phi_1,phi_3\n0,0.1,0.2\n1,0.2,0.3\n2,0.1,0.1\n")
    add("unknown_columns", b"a,b,c\n1,2,3\n4,5,6\n")
    add("poon_ragged", b"0 1 2 0\n1 2 3\n2 3 4 0\n")
    add("five_unnamed", b"1,2,3,4,5\n6,7,8,9,10\n")
    add("xy_only", b"X,Y\n1,2\n3,4\n5,6\n")
    add(
        "huge_frame_numbers",
        b"frame,point,x,y\n"
        + b"".join(f"{f * 10**300:.0f},{p},{p},{f}\n".encode() for f in range(4) for p in range(3)),
        fps=1.0,
    )
    add("excel_zip", _zip(root / "_x.zip", {"[Content_Types].xml": b"<x/>", "xl/a.xml": b"<a/>"}).read_bytes(), ".xlsx")
    add("zip_no_members", _zip(root / "_e.zip", {}).read_bytes(), ".zip")
    add("zip_readme_only", _zip(root / "_r.zip", {"README.txt": b"hello"}).read_bytes(), ".zip")
    add("long_name_" + "x" * 150, b"time,phi_1\n0,0\n")
    add("cr_only_lines", sample.replace(b"\n", b"\r"))
    add("form_feeds", b"\x0c" * 200_000 + b"time,phi_1\n")
    add("unicode_header", "tīme,phī_1,φ_2\n0,1,2\n1,2,3\n".encode())
    add("quotes", b'"time","phi_1","phi_2"\n"0","0.1","0.2"\n"1",0.2,"0.3\n')
    add("bom_then_binary", b"\xef\xbb\xbf" + os.urandom(1000))
    add("gzip", b"\x1f\x8b\x08\x00" + os.urandom(500), ".gz")
    add("huge_number_text", b"time,phi_1,phi_2\n0," + b"9" * 400 + b",0\n1,0,0\n2,0,0\n")
    missing = root / "does_not_exist.csv"
    cases.append(Case("missing_file", missing))
    empty_dir = root / "empty_folder"
    empty_dir.mkdir(exist_ok=True)
    cases.append(Case("empty_folder", empty_dir))
    # --- options that are themselves bad
    for name, opts in {
        "opt_fps_zero": {"fps": 0.0},
        "opt_fps_nan": {"fps": float("nan")},
        "opt_fps_str": {"fps": "fast"},
        "opt_wall_inf": {"wall_angle": float("inf")},
        "opt_pixel_negative": {"pixel_size": -1.0},
        "opt_n_rods_zero": {"n_rods": 0},
        "opt_n_rods_float": {"n_rods": 2.5},
        "opt_n_rods_nan": {"n_rods": float("nan")},
        "opt_policy": {"length_policy": "stretch"},
        "opt_period_neg": {"period": -0.04},
        "opt_max_bytes_zero": {"max_bytes": 0},
    }.items():
        cases.append(Case(name, SAMPLE, opts))
    return cases


def mutate(data: bytes, rng: random.Random) -> bytes:
    """One to three random edits of a text table: bytes, fields, lines, directives."""
    lines = data.split(b"\n")
    for _ in range(rng.randint(1, 3)):
        op = rng.randrange(10)
        i = rng.randrange(len(lines))
        if op == 0 and lines[i]:  # flip a byte
            b = bytearray(lines[i])
            j = rng.randrange(len(b))
            b[j] = rng.randrange(256)
            lines[i] = bytes(b)
        elif op == 1:
            del lines[i]
        elif op == 2:
            lines.insert(i, lines[i])
        elif op == 3:
            j = rng.randrange(len(lines))
            lines[i], lines[j] = lines[j], lines[i]
        elif op == 4:  # replace a field
            fields = lines[i].split(b",")
            k = rng.randrange(len(fields))
            fields[k] = rng.choice(
                [
                    b"nan",
                    b"inf",
                    b"-inf",
                    b"1e309",
                    b"",
                    b"-0",
                    b"1e-320",
                    b"abc",
                    b"1,5",
                    b"0x1f",
                    b"9" * 50,
                    b"\xff\xfe",
                    b'"',
                    b"1e6",
                ]
            )
            lines[i] = b",".join(fields)
        elif op == 5:  # a directive
            lines.insert(
                0,
                rng.choice(
                    [
                        b"# fps: 0",
                        b"# fps: -1",
                        b"# fps: 1e308",
                        b"# wall_angle: nan",
                        b"# wall_angle: 1e300",
                        b"# units: parsecs",
                        b"# y_axis: sideways",
                        b"# fps: 1000",
                        b"# wall_angle: 3.14",
                    ]
                ),
            )
        elif op == 6:  # truncate the file
            lines = lines[: max(1, i)]
        elif op == 7 and lines[i]:  # cut a line short
            lines[i] = lines[i][: rng.randrange(len(lines[i]))]
        elif op == 8:  # change the separator on one line
            lines[i] = lines[i].replace(b",", rng.choice([b";", b"\t", b" ", b",,"]))
        else:  # add columns
            lines[i] = lines[i] + b",1" * rng.randint(1, 5)
    return b"\n".join(lines)


def mutated(root: Path, *, count: int = 150, seed: int = 12) -> list[Case]:
    """``count`` seeded mutations of the shipped sample files."""
    root.mkdir(parents=True, exist_ok=True)
    rng = random.Random(seed)
    sources = [(p.stem, p.read_bytes()) for p in SAMPLES]
    cases = []
    for k in range(count):
        stem, data = sources[k % len(sources)]
        p = root / f"mut{k:03d}_{stem}.csv"
        p.write_bytes(mutate(data, rng))
        cases.append(Case(p.stem, p))
    return cases


def zip_of(frames: int, *, k: int = 0) -> bytes:
    """A small valid ImageJ zip (for tests that need one in memory)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for f in range(frames):
            zf.writestr(f"f{f}.txt", _xy_text(f + k))
    return buf.getvalue()
