"""The fuzz worker of tests/test_hostile.py (run as a script, one process for all the cases).

    python fuzz_models.py MODEL_BIN MODEL_TXT IMAGES WORK SEED CASES REFINE_CASES

Each case copies the binary or the text model (alternately), mutates the bytes of one of its files
at random (overwrites, bit flips, insertions, deletions, truncation, a copied slice; for text also a
token swapped for an odd number), and then loads it as ``refine-cameras`` does: ``load_model``, a
``Scene`` with its image checks, ``check_refinable``. The first REFINE_CASES cases that load are
also refined for a few steps through ``posesplat.cli.main``. An `InputError` (or a refined run
ending 0 or 2) is fine; any other exception is printed as ``FAIL <case> <exception>`` and the
worker goes on. Before each case it prints ``CASE <n>`` (flushed): a crash or hang of the
interpreter shows which case it was in. The last line is ``DONE <cases> <loaded> <refined>``.
"""

from __future__ import annotations

import contextlib
import io
import random
import shutil
import sys
import traceback
from pathlib import Path

ODD_TOKENS = ["nan", "inf", "-inf", "-1", "0", "1e400", "-1e-400", "18446744073709551616", "4294967296",
              "99999999999999999999999", "0x10", "1_0", "", "\x00", "é", "..", "/", "PINHOLE", "FISHEYE"]


def mutate(data: bytes, rng: random.Random, text: bool) -> bytes:
    b = bytearray(data)
    kind = rng.choice(["overwrite", "flip", "insert", "delete", "truncate", "slice"] + (["token"] * 3 if text else []))
    if not b:
        return bytes(rng.randrange(256) for _ in range(rng.randint(1, 16)))
    if kind == "overwrite":
        for _ in range(rng.randint(1, 8)):
            b[rng.randrange(len(b))] = rng.randrange(256)
    elif kind == "flip":
        for _ in range(rng.randint(1, 4)):
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)
    elif kind == "insert":
        i = rng.randrange(len(b) + 1)
        b[i:i] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 16)))
    elif kind == "delete":
        i = rng.randrange(len(b))
        del b[i:i + rng.randint(1, 16)]
    elif kind == "truncate":
        del b[rng.randrange(len(b)):]
    elif kind == "slice":
        i = rng.randrange(len(b))
        j = min(len(b), i + rng.randint(1, 64))
        k = rng.randrange(len(b) + 1)
        b[k:k] = b[i:j]
    else:  # a token of a data line swapped for an odd one
        lines = bytes(b).split(b"\n")
        data_lines = [n for n, line in enumerate(lines) if line.strip() and not line.startswith(b"#")]
        if not data_lines:
            return bytes(b)
        n = rng.choice(data_lines)
        tok = lines[n].split(b" ")
        tok[rng.randrange(len(tok))] = rng.choice(ODD_TOKENS).encode("utf-8")
        lines[n] = b" ".join(tok)
        return b"\n".join(lines)
    return bytes(b)


def main(argv: list[str]) -> int:
    model_bin, model_txt, images, work = (Path(a) for a in argv[:4])
    seed, cases, refine_cases = int(argv[4]), int(argv[5]), int(argv[6])
    from posesplat.cli import main as cli_main
    from posesplat.errors import InputError
    from posesplat.scene import Scene, load_model

    loaded = refined = 0
    for n in range(cases):
        print(f"CASE {n}", flush=True)
        rng = random.Random(seed * 100003 + n)
        src = model_bin if n % 2 == 0 else model_txt
        case = work / f"case{n}"
        shutil.copytree(src, case)
        files = sorted(p for p in case.iterdir() if p.is_file())
        victim = rng.choice(files)
        victim.write_bytes(mutate(victim.read_bytes(), rng, text=victim.suffix == ".txt"))
        try:
            rec, fmt = load_model(case)
            scene = Scene(rec, images, downscale=4.0, model_format=fmt, model_path=case)
            scene._check_image_files()
            scene.check_refinable()
            loaded += 1
        except InputError as e:
            if "\n" in str(e):
                print(f"FAIL {n} {victim.name}: a message of several lines: {str(e)!r}", flush=True)
            shutil.rmtree(case)
            continue
        except BaseException as e:  # noqa: BLE001 - anything else is what the fuzz looks for
            print(f"FAIL {n} {victim.name}: {type(e).__name__}: {e!s:.300}", flush=True)
            traceback.print_exc()
            shutil.rmtree(case)
            continue
        if refined < refine_cases:
            err = io.StringIO()
            try:
                with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                    rc = cli_main([str(case), "--images", str(images), "--out", str(work / f"out{n}"), "--quiet",
                                   "--no-rerun", "--set", "optim.steps=3", "--set", "cameras.warmup=1",
                                   "--set", "cameras.final_ba_splat_steps=1", "--set", "data.downscale=8",
                                   "--set", "optim.threads=1", "--set", "splats.sh_degree=0"])
                if rc not in (0, 2) or (rc == 2 and len(err.getvalue().splitlines()) != 1):
                    print(f"FAIL {n} {victim.name}: refine-cameras ended {rc}: {err.getvalue()!r:.300}", flush=True)
            except BaseException as e:  # noqa: BLE001
                print(f"FAIL {n} {victim.name}: refine-cameras raised {type(e).__name__}: {e!s:.300}", flush=True)
                traceback.print_exc()
            refined += 1
            shutil.rmtree(work / f"out{n}", ignore_errors=True)
        shutil.rmtree(case)
    print(f"DONE {cases} {loaded} {refined}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
