"""Compiled NLP solvers in a bounded compile time: the solver's functions split into pieces.

``collocation.compiled_solver`` hands the whole expanded NLP to CasADi's JIT: one C file holds
every function the solver evaluates, and its Hessian of the Lagrangian is one C function of
straight-line code over the whole horizon (the expanded NLP inlines every stage). gcc's time on
one function grows faster than its length: the reference arm's file takes 2-4 min at -O1, the
7-joint Panda's was still in ``cc1`` after 32 min (docs/robot_model.md).

Here the same functions (the ones the uncompiled solver built: ``nlp_hess_l``, ``nlp_jac_g``,
...; CasADi's own, so the solver evaluates exactly what it would uncompiled) are cut by their
output nonzeros into pieces of at most ``max_instructions`` SX instructions each. The nonzeros
are sorted by the entries of x they depend on and cut where the two sides depend on disjoint
entries: the stage boundaries, where a cut costs nothing (measured: the pieces' instructions sum
to 1.00-1.02x the function's; cut anywhere else they recompute a stage's shared work, 1.5-2.5x).
Each piece is its own C function in its own file, compiled by ``jobs`` gcc processes side by
side; a small MX function per solver function calls the pieces and puts their nonzeros back in
the function's order and sparsity, and the solver takes these through CasADi's function cache
(the ``cache`` option: a function already cached is not generated).

The compiled libraries are cached on disk (a folder per NLP, solver plugin, flags and piece size
under the planner's cache folder, shared by the passes of one plugin: the cold and warm fatrop
passes evaluate the same functions) with a manifest of the pieces, so a later process loads them
in seconds. Nothing here changes the NLP: the same solver, its functions compiled.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

SPLIT_FLAGS = ("-O1",)            # gcc's optimisation level for the pieces
MAX_PIECE_INSTRUCTIONS = 150_000  # SX instructions per C function: a Panda stage's Hessian (128 k) in one
COMPILE_JOBS = 2                  # gcc processes side by side (the machine's cores)
MANIFEST = "manifest.json"
# Made by the solver but not evaluated in a fatrop solve (measured: 0 calls; the multipliers of
# p after a solve): left to CasADi, which builds it with the solver (the Panda's: 0.48 M of 6.1 M
# instructions, 6 of 59 pieces)
NOT_COMPILED = frozenset({"nlp_grad"})


@dataclass
class BuildReport:
    """What a compile (or a cache load) of one solver cost."""

    cached: bool = False
    build_s: float = 0.0           # the uncompiled solver's functions (CasADi's derivatives)
    split_s: float = 0.0           # cutting them into pieces and writing the C code
    compile_s: float = 0.0         # gcc, wall time
    load_s: float = 0.0            # loading the libraries and making the solver
    instructions: int = 0          # SX instructions of the solver's functions
    piece_instructions: int = 0    # the same summed over the pieces (shared work recomputed)
    pieces: int = 0
    c_bytes: int = 0
    functions: dict[str, int] = field(default_factory=dict)   # name -> pieces


def cache_folder(plugin: str, nlp: dict[str, Any], solver_opts: dict[str, Any], cache_dir: str | None,
                 flags: tuple[str, ...], max_instructions: int) -> Path:
    """The folder of this NLP's compiled pieces, keyed by what the functions depend on: CasADi's
    version, the solver plugin, ``expand``, the serialised NLP, the flags and the piece size. Not
    the solver's own options (tolerances, barrier): the cold and warm fatrop passes share one
    compile."""
    digest = hashlib.sha256()
    for part in (ca.CasadiMeta.version(), plugin, repr(solver_opts.get("expand")), " ".join(flags),
                 str(max_instructions), "split-1"):
        digest.update(part.encode())
    digest.update(ca.Function("nlp", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]]).serialize().encode())
    folder = Path(cache_dir or os.environ.get("PURPOSE_CACHE_DIR") or Path.home() / ".cache" / "purpose")
    return folder / f"{plugin}-split-{digest.hexdigest()[:20]}"


def split_compiled_solver(name: str, plugin: str, nlp: dict[str, Any], solver_opts: dict[str, Any],
                          cache_dir: str | None = None, flags: tuple[str, ...] = SPLIT_FLAGS,
                          max_instructions: int = MAX_PIECE_INSTRUCTIONS, jobs: int = COMPILE_JOBS,
                          report: BuildReport | None = None) -> Any:
    """``ca.nlpsol(name, plugin, nlp, solver_opts)`` with its functions compiled in pieces (see
    the module docstring), from the disk cache when this NLP was compiled before. Raises
    RuntimeError if gcc fails (as ``collocation.compiled_solver``)."""
    report = report if report is not None else BuildReport()
    folder = cache_folder(plugin, nlp, solver_opts, cache_dir, flags, max_instructions)
    if not (folder / MANIFEST).exists():
        _compile_pieces(name, plugin, nlp, solver_opts, folder, flags, max_instructions, jobs, report)
    else:
        report.cached = True
    t0 = time.perf_counter()
    manifest = json.loads((folder / MANIFEST).read_text())
    functions = {fn: _assemble(fn, spec, folder) for fn, spec in manifest["functions"].items()}
    solver = ca.nlpsol(name, plugin, nlp, {**solver_opts, "cache": functions})
    report.load_s = time.perf_counter() - t0
    return solver


def _compile_pieces(name: str, plugin: str, nlp: dict[str, Any], solver_opts: dict[str, Any], folder: Path,
                    flags: tuple[str, ...], max_instructions: int, jobs: int, report: BuildReport) -> None:
    t0 = time.perf_counter()
    plain = ca.nlpsol(name, plugin, nlp, solver_opts)      # CasADi makes the functions it evaluates
    originals = {fn: plain.get_function(fn) for fn in plain.get_function()}
    report.build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    folder.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=folder.name + ".", dir=folder.parent))
    try:
        manifest: dict[str, Any] = {"functions": {}, "flags": list(flags)}
        sources: list[Path] = []
        for fn, f in originals.items():
            if fn in NOT_COMPILED:
                continue
            if not f.is_a("SXFunction"):
                raise RuntimeError(f"{fn} is not an SX function (the split needs the expanded NLP)")
            report.instructions += f.n_instructions()
            pieces, order = split_outputs(f, max_instructions, fn)
            spec: dict[str, Any] = {
                "in": [[f.name_in(i), f.sparsity_in(i).serialize()] for i in range(f.n_in())],
                "out": [[f.name_out(i), f.sparsity_out(i).serialize()] for i in range(f.n_out())],
                "pieces": [],
                "order": order,
            }
            for piece in pieces:
                source = work / f"{piece.name()}.c"
                gen = ca.CodeGenerator(source.name)
                gen.add(piece)
                gen.generate(f"{work}/")
                sources.append(source)
                report.c_bytes += source.stat().st_size
                report.piece_instructions += piece.n_instructions()
                spec["pieces"].append([source.with_suffix(".so").name, piece.name(), piece.nnz_out(0)])
            report.pieces += len(pieces)
            report.functions[fn] = len(pieces)
            manifest["functions"][fn] = spec
        report.split_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        compile_sources(sources, flags, jobs)
        report.compile_s = time.perf_counter() - t0
        (work / MANIFEST).write_text(json.dumps(manifest))
        for source in sources:
            source.unlink()
        try:
            work.rename(folder)           # atomic: a concurrent planner sees all pieces or none
        except OSError:                   # another process finished first: use its folder
            pass
    finally:
        if work.exists():
            shutil.rmtree(work, ignore_errors=True)


def split_outputs(f: ca.Function, max_instructions: int, prefix: str = "piece") -> tuple[list[ca.Function], list[int]]:
    """SX functions ``prefix_p0``, ``prefix_p1``, ... of ``f``'s inputs that together return all
    of ``f``'s output nonzeros (its outputs' nonzeros one after the other), each of at most
    ``max_instructions`` instructions (or a single nonzero), and ``order``: the pieces' outputs,
    concatenated, are those nonzeros in this order.

    The nonzeros are sorted by the first entry of ``f``'s first input (the NLP's x) they depend
    on; where the x entries of everything before a point and of everything after it are disjoint
    (a stage boundary) the pieces may be cut for free: nothing is computed on both sides. Whole
    stages are packed into pieces up to ``max_instructions``; a stage above it is halved until
    small enough (its pieces recompute what they share)."""
    args = f.sx_in()
    outs = [o.nz[:] for o in f.call(args) if o.nnz() > 0]
    if not outs:
        return [], []
    first, last = _dependencies(f)
    order = [int(i) for i in np.lexsort((last, first))]
    nz = ca.vertcat(*outs)[order]
    segments = _free_runs(first[order], last[order])

    def size(lo: int, hi: int) -> int:
        return int(ca.Function("piece", args, [nz[lo:hi]]).n_instructions())

    def halved(lo: int, hi: int) -> list[tuple[int, int]]:
        if hi - lo <= 1 or size(lo, hi) <= max_instructions:
            return [(lo, hi)]
        mid = (lo + hi) // 2
        return halved(lo, mid) + halved(mid, hi)

    ranges: list[tuple[int, int]] = []
    packed: tuple[int, int, int] | None = None      # (lo, hi, instructions) of the piece being packed
    for lo, hi in segments:
        n = size(lo, hi)
        if packed is not None and packed[2] + n <= max_instructions:
            packed = (packed[0], hi, packed[2] + n)
            continue
        if packed is not None:
            ranges.append(packed[:2])
            packed = None
        if n <= max_instructions:
            packed = (lo, hi, n)
        else:
            ranges += halved(lo, hi)
    if packed is not None:
        ranges.append(packed[:2])
    pieces = [ca.Function(f"{prefix}_p{i}", args, [nz[lo:hi]]) for i, (lo, hi) in enumerate(ranges)]
    return pieces, order


def _dependencies(f: ca.Function) -> tuple[np.ndarray, np.ndarray]:
    """(first, last) entry of input 0 each output nonzero of ``f`` depends on (none: n_in0, -1)."""
    n_in = f.nnz_in(0)
    first, last = [], []
    for o in range(f.n_out()):
        k = f.nnz_out(o)
        if k == 0:
            continue
        lo = np.full(k, n_in)
        hi = np.full(k, -1)
        rows, cols = f.jac_sparsity(o, 0, True).get_triplet()
        if rows:
            np.minimum.at(lo, np.asarray(rows), np.asarray(cols))
            np.maximum.at(hi, np.asarray(rows), np.asarray(cols))
        first.append(lo)
        last.append(hi)
    return np.concatenate(first), np.concatenate(last)


def _free_runs(first: np.ndarray, last: np.ndarray) -> list[tuple[int, int]]:
    """The runs of the (sorted) nonzeros between free cuts: every x entry a nonzero before a cut
    depends on precedes every x entry one after it depends on."""
    reach = np.maximum.accumulate(last)
    cuts = [i + 1 for i in range(len(first) - 1) if reach[i] < first[i + 1]]
    bounds = [0, *cuts, len(first)]
    return list(zip(bounds[:-1], bounds[1:], strict=True))


def compile_sources(sources: list[Path], flags: tuple[str, ...], jobs: int) -> None:
    """gcc each C file into a shared library beside it, ``jobs`` at a time (the largest first)."""
    queue = sorted(sources, key=lambda s: -s.stat().st_size)
    running: list[tuple[Path, subprocess.Popen[bytes]]] = []
    failed: list[str] = []
    while queue or running:
        while queue and len(running) < max(jobs, 1):
            src = queue.pop(0)
            cmd = ["gcc", *flags, "-fPIC", "-shared", str(src), "-o", str(src.with_suffix(".so")), "-lm"]
            try:
                running.append((src, subprocess.Popen(cmd, stderr=subprocess.PIPE)))
            except OSError as exc:          # no gcc
                raise RuntimeError(f"cannot run gcc: {exc}") from exc
        src, proc = running.pop(0)
        _, err = proc.communicate()
        if proc.returncode != 0:
            failed.append(f"{src.name}: {err.decode(errors='replace').strip()[-300:]}")
    if failed:
        raise RuntimeError("gcc failed: " + "; ".join(failed))


def _assemble(fn: str, spec: dict[str, Any], folder: Path) -> ca.Function:
    """The solver function ``fn`` from its compiled pieces: call each, concatenate their nonzeros
    and give every output its sparsity back."""
    args = [ca.MX.sym(n, ca.Sparsity.deserialize(sp)) for n, sp in spec["in"]]
    parts = [ca.external(symbol, str(folder / lib))(*args) for lib, symbol, _ in spec["pieces"]]
    nz = ca.vertcat(*parts) if parts else ca.MX(0, 1)
    if parts:
        position = np.empty(len(spec["order"]), dtype=int)
        position[spec["order"]] = np.arange(len(spec["order"]))
        nz = nz[position.tolist()]                      # the pieces' order -> the outputs' order
    outs = []
    offset = 0
    for _, sp_text in spec["out"]:
        sp = ca.Sparsity.deserialize(sp_text)
        k = sp.nnz()
        outs.append(ca.sparsity_cast(nz[offset:offset + k], sp) if k else ca.MX(sp.size1(), sp.size2()))
        offset += k
    return ca.Function(fn, args, outs, [n for n, _ in spec["in"]], [n for n, _ in spec["out"]])
