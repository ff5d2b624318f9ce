"""``labrig batch ...``: many sessions or images at once on Dask distributed (install ``labrig[distributed]``).

    labrig batch fit-psf SESSION.h5... [fit-psf's options] [--scheduler tcp://HOST:8786] [--workers N]
    labrig batch translucency INPUT... --out-dir DIR [translucency's options] [--scheduler ...]

Without ``--scheduler`` an embedded cluster runs on 127.0.0.1: one worker process per core, each with
cores / workers numba threads. ``--scheduler tcp://HOST:8786`` (or ``tls://``) uses a running cluster
(``dask scheduler`` and ``dask worker tcp://HOST:8786``; on SLURM/PBS, dask-jobqueue); see docs/batch.md. A
Dask scheduler runs whatever its clients send it: use TLS or a trusted network.

fit-psf: the fits ``labrig fit-psf SESSION.h5`` makes, with its seeds and fingerprints (a fit stored for the
same inputs is skipped, whichever command made it; the numbers equal the serial command's on the same
machine). This process reads each session and writes the results into it, holding its lock; the workers
get each capture's frames as read (they make the profile and fit it), so they need no access to the files. A session open elsewhere is skipped
and said; a file that is not a session with PSF captures is said, and the others are done. The JSON printed
holds one entry per session (``status``: done, locked, bad or failed).

translucency: ``labrig translucency INPUT -o DIR/NAME`` per input, with the same options (NAME: the input's
file name; a session's stem + .tif; ``--ext png`` for another format); the workers read and write the
files, so on a cluster they need the folders too. Each output is written under a temporary name and
renamed when complete.

Exit status: 0 all done; 1 a session or input could not be done (the others are); 3 (fit-psf) a fit did
not pass its checks (without --accept-warnings); 2 a usage error.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import sys
import time
from collections.abc import Sequence
from typing import Any, TextIO

from labrig.errors import ConfigError, LabrigError
from labrig.ui.commands import fit_psf as fit_psf_cmd
from labrig.ui.commands import translucency as translucency_cmd


def _options_of(register, name: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(add_help=False)
    register(parser.add_subparsers(dest="x"))
    return parser._subparsers._group_actions[0].choices[name]  # type: ignore[union-attr,index]


def _copy_options(src: argparse.ArgumentParser, dst: argparse.ArgumentParser, skip: set[str]) -> None:
    """Every optional argument of ``src`` but ``skip`` (dests) onto ``dst``, mutually exclusive groups kept."""
    grouped = {}
    for grp in src._mutually_exclusive_groups:
        new = dst.add_mutually_exclusive_group(required=grp.required)
        for a in grp._group_actions:
            grouped[id(a)] = new
    for a in src._actions:
        if not a.option_strings or a.dest in skip or isinstance(a, argparse._HelpAction):
            continue
        (grouped.get(id(a)) or dst)._add_action(a)


def _cluster_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("cluster")
    g.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="a running Dask scheduler (tcp://HOST:8786, tls://HOST:8786) [an embedded LocalCluster]")
    g.add_argument("--workers", type=int, default=None, metavar="N",
                   help="workers of the embedded cluster [one per core]")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("batch", help="many sessions or images at once on Dask distributed (labrig[distributed])",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    bsub = p.add_subparsers(dest="batch_command", metavar="BATCHCOMMAND")
    fp = bsub.add_parser("fit-psf", help="labrig fit-psf over many sessions", description=__doc__,
                         formatter_class=argparse.RawDescriptionHelpFormatter)
    fp.add_argument("sessions", nargs="+", metavar="SESSION.h5")
    _copy_options(_options_of(fit_psf_cmd.register, "fit-psf"), fp, {"profile", "lsq"})
    _cluster_options(fp)
    fp.set_defaults(func=run_fit_psf)
    tr = bsub.add_parser("translucency", help="labrig translucency over many images or sessions, one setting",
                         description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    tr.add_argument("inputs", nargs="+", metavar="INPUT")
    tr.add_argument("--out-dir", required=True, metavar="DIR", help="folder for the outputs")
    tr.add_argument("--ext", default=None, metavar="EXT", help="output format (tif, png, jpg) [the input's; .tif "
                    "for a session]")
    src = _options_of(translucency_cmd.register, "translucency")
    _copy_options(src, tr, {"output", "components", "overwrite"})
    tr.add_argument("--components", action="store_true", help="also write each input's components into "
                    "DIR/<name>.components/")
    tr.add_argument("--overwrite", action="store_true", help="replace outputs that exist")
    _cluster_options(tr)
    tr.set_defaults(func=run_translucency, _translucency_parser=src)
    p.set_defaults(func=lambda a: p.print_help() or 2)


def run_fit_psf(args: argparse.Namespace) -> int:
    from labrig.batch import connect, fit_sessions

    settings = fit_psf_cmd.model_settings(args)
    absolute = fit_psf_cmd.absolute_options(args)  # checked before the cluster starts
    samples = fit_psf_cmd.samples_of(args)
    with connect(args.scheduler, workers=args.workers) as cl:
        summary = fit_sessions(cl.client, args.sessions, model=fit_psf_cmd.model_of(args), settings=settings,
                               seed=args.seed, kind_optics=fit_psf_cmd.kind_optics(args),
                               max_steps=args.max_steps, nwalkers=args.nwalkers,
                               gain_e_per_count=args.gain_e_per_count, read_noise_e=args.read_noise_e,
                               n_bins=args.bins, refit=args.refit, flat_capture=args.flat_capture, samples=samples,
                               texture=args.texture or "auto", **absolute)
    print(json.dumps(summary, indent=args.indent if args.indent > 0 else None, default=str))
    rc = 0
    for s in summary["sessions"]:
        if s["status"] != "done":
            rc = 1
            why = s.get("error") or "; ".join(f"{e['capture']} {e['channel']}: {e['error']}" for e in s["errors"])
            print(f"labrig batch fit-psf: {s['session']}: {s['status']}: {why}", file=sys.stderr)
    failed = [(s["session"], e) for s in summary["sessions"] for e in s["fitted"] + s["skipped"]
              if e.get("checks_ok") is False]
    for where, e in failed:
        print(f"labrig batch fit-psf: warning: {where} {e['capture']} {e['channel']}: "
              + "; ".join(e.get("warnings") or []), file=sys.stderr)
    n = len(summary["sessions"])
    print(f"labrig batch fit-psf: {sum(s['status'] == 'done' for s in summary['sessions'])}/{n} session(s) done, "
          f"{summary['fits']} fit(s) in {summary['seconds']:.1f} s", file=sys.stderr)
    if rc == 0 and failed and not args.accept_warnings:
        print(f"labrig batch fit-psf: exit {fit_psf_cmd.EXIT_CHECKS}: {len(failed)} fit(s) did not pass their "
              "checks; pass --accept-warnings to accept them", file=sys.stderr)
        return fit_psf_cmd.EXIT_CHECKS
    return rc


def _forwarded(args: argparse.Namespace, parser: argparse.ArgumentParser) -> list[str]:
    """The translucency options given, as command-line words for ``labrig translucency``."""
    words: list[str] = []
    for a in parser._actions:
        if not a.option_strings or a.dest in ("help", "output", "components", "overwrite"):
            continue
        v = getattr(args, a.dest, None)
        if v is None or v == a.default:
            continue
        if isinstance(a, argparse._StoreTrueAction):
            words.append(a.option_strings[-1])
        else:
            words += [a.option_strings[-1], str(v)]
    return words


def run_translucency(args: argparse.Namespace) -> int:
    from labrig.batch import connect

    if args.ext is not None and args.ext.lower().lstrip(".") not in ("tif", "tiff", "png", "jpg", "jpeg"):
        raise ConfigError(f"--ext takes tif, png or jpg, not {args.ext!r}", source="--ext")
    argv = _forwarded(args, args._translucency_parser)
    with connect(args.scheduler, workers=args.workers) as cl:
        res = translucency_images(cl.client, args.inputs, args.out_dir, argv, ext=args.ext,
                                  components=args.components, overwrite=args.overwrite)
    for r in res["images"]:
        head = f"== {r['input']} -> {r['output']}" if r["rc"] == 0 else f"== {r['input']}: failed (exit {r['rc']})"
        print(head)
        print(r["text"].rstrip())
        if r["error"]:
            print(f"labrig batch translucency: {r['input']}: error: {r['error']}", file=sys.stderr)
    n = len(res["images"])
    print(f"labrig batch translucency: {n - res['failed']}/{n} done in {res['seconds']:.1f} s", file=sys.stderr)
    return 1 if res["failed"] else 0



def translucency_one(argv: list[str], output: str, partial: str, components: str | None) -> dict[str, Any]:
    """``labrig translucency`` on one input (its parser and run), writing ``partial`` (and the components into
    ``components + '.partial'``), renamed to ``output`` (``components``) once complete; returns the exit
    status and what the command printed."""
    import argparse
    import shutil

    from labrig.ui.commands import translucency

    parser = argparse.ArgumentParser(prog="labrig translucency")
    sub = parser.add_subparsers(dest="command")
    translucency.register(sub)
    args = parser.parse_args(["translucency", *argv, "-o", partial]
                             + (["--components", components + ".partial"] if components else []))
    text = io.StringIO()
    with contextlib.redirect_stdout(text), contextlib.redirect_stderr(text):
        try:
            rc = int(args.func(args) or 0)
        except (LabrigError, OSError) as err:
            return {"rc": 1, "text": text.getvalue(), "error": str(err)}
    if rc == 0:
        if components:
            if os.path.isdir(components):
                shutil.rmtree(components)
            os.replace(components + ".partial", components)
        os.replace(partial, output)
    return {"rc": rc, "text": text.getvalue().replace(partial, output), "error": None}


def _partial_name(output: str) -> str:
    head, tail = os.path.split(output)
    stem, ext = os.path.splitext(tail)
    return os.path.join(head, f".{stem}.partial{ext}")


def translucency_images(client: Any, inputs: Sequence[str], out_dir: str, argv: list[str], *, ext: str | None = None,
                        components: bool = False, overwrite: bool = False,
                        log: TextIO | None = None) -> dict[str, Any]:
    """Run ``labrig translucency INPUT -o OUT_DIR/NAME ARGV...`` for every input on the cluster.

    NAME is the input's file name (a session's: its stem + ``.tif``; ``ext`` gives another format); with
    ``components`` each input's components go to ``OUT_DIR/<stem>.components/``. Outputs are checked before
    any work starts (an existing one needs ``overwrite``; two inputs of one name are refused). Returns
    ``{"images": [{"input", "output", "rc", "text", "error"}...], "failed": n, "seconds": s}``."""
    from labrig.batch import Progress, import_distributed

    distributed = import_distributed()
    t0 = time.perf_counter()
    os.makedirs(out_dir, exist_ok=True)
    plan = []
    seen: dict[str, str] = {}
    for src in inputs:
        stem, e = os.path.splitext(os.path.basename(src))
        if e.lower() in (".h5", ".hdf5"):
            e = ".tif"
        out = os.path.join(out_dir, stem + (("." + ext.lstrip(".")) if ext else e))
        if out in seen:
            raise ConfigError(f"{src} and {seen[out]} would both write {out}; put them in separate batches",
                              source="--out-dir")
        seen[out] = src
        if os.path.abspath(out) == os.path.abspath(src):
            raise ConfigError(f"{out} is an input; choose another --out-dir", source="--out-dir")
        if os.path.exists(out) and not overwrite:
            raise ConfigError(f"{out} exists; pass --overwrite to replace it", source="--out-dir")
        comp = os.path.join(out_dir, stem + ".components") if components else None
        plan.append((src, out, _partial_name(out), comp))
    futs = {}
    for src, out, partial, comp in plan:
        f = client.submit(translucency_one, [src, *argv] + (["--overwrite"] if overwrite else []), out, partial,
                          comp, pure=False)
        futs[f] = (src, out, partial, comp)
    prog = Progress("images", log)
    rows: dict[str, dict[str, Any]] = {}
    failed = 0
    for fut in distributed.as_completed(list(futs)):
        src, out, partial, comp = futs[fut]
        try:
            r = fut.result()
        except Exception as err:
            r = {"rc": 1, "text": "", "error": f"{type(err).__name__}: {err}"}
        for leftover in (partial,):  # a task that died or failed leaves no partial output behind
            with contextlib.suppress(FileNotFoundError):
                os.unlink(leftover)
        if comp:
            import shutil

            shutil.rmtree(comp + ".partial", ignore_errors=True)
        failed += r["rc"] != 0
        rows[src] = {"input": src, "output": out if r["rc"] == 0 else None, **r}
        prog.update(len(rows), len(plan), failed)
    prog.close()
    return {"images": [rows[s] for s, *_ in plan], "failed": failed, "seconds": time.perf_counter() - t0}


