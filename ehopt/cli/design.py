"""``ehopt design [--study FILE] [--port N] [--no-browser] [--save-root DIR]``: the design page."""

from __future__ import annotations

import argparse
from pathlib import Path

from ehopt.cli.common import UsageError

NAME = "design"
DEFAULT_PORT = 8765
RESULTS = Path("results")  # saved tune results: RESULTS/<study name> by default

DESCRIPTION = (
    "Serve the interactive design page on http://127.0.0.1:PORT/ (this machine only) and open "
    "it in the browser, for the study's servo family (its preset's): sliders and fields for "
    "Kp and Kd (log scale), the study's step amplitudes (in the family's display unit: rad "
    "for the seed's rotary servo, mm for the cylinder) and overrides of the parameters the "
    "family offers (the rotary servo's Tc, Le, Kh, B, u_max; SI units); the exact step "
    "responses (and the family's chosen states, such as chamber pressures) and u(t) with "
    "rise time, overshoot, final error and settling time, the zero-overshoot bound and the "
    "time-optimal trajectory; the (Kp, Kd) "
    "landscape (click it to move the gains); the root locus and the open-loop Bode with the "
    "margins at a named operating point; 'tune from here' (the tuning NLP warm-started at the "
    "current gains, certified on the exact plant) and 'save' (a study file and the report of "
    "the current design into a folder under the save root). Everything is served from the "
    "package (no network). The server obeys no other web page: it refuses (403) a request "
    "whose Host is not 127.0.0.1:PORT or localhost:PORT and a POST from another Origin, "
    "accepts only application/json bodies (415 otherwise), and saves only into folders "
    "named relative to the save root (422 for an absolute path or one leaving it). "
    "Needs the optional extra: pip install -e '.[design]'."
)
EPILOG = (
    "Ctrl-C (SIGINT) or SIGTERM stops the server cleanly (exit 0). Exit code 2: bad options, "
    "an invalid study file, the port cannot be bound, or the design extra is not installed."
)


def register(subparsers) -> None:
    p = subparsers.add_parser(NAME, help="the interactive design page (local web server)",
                              description=DESCRIPTION, epilog=EPILOG)  # fmt: skip
    p.add_argument("--study", type=Path, default=None, metavar="FILE.toml",
                   help="tuning study file, any family's (default: the built-in study of the "
                        "rotary servo, steps up 1 rad and down 0.65 rad; schema in "
                        "ehopt.tuning.study_file)")  # fmt: skip
    p.add_argument("--port", type=int, default=DEFAULT_PORT, metavar="N",
                   help="TCP port on 127.0.0.1, 0: any free one (default %(default)s)")  # fmt: skip
    p.add_argument("--no-browser", action="store_true",
                   help="do not open a browser; only print the address")  # fmt: skip
    p.add_argument("--quick", action="store_true",
                   help="tune from here with the quick NLP settings (coarse grid, seconds) and a "
                        "coarse landscape when one must be computed: a smoke test")  # fmt: skip
    p.add_argument("--warm-up", type=int, default=5, metavar="N",
                   help="at start, simulate an N x N log grid of gains twice to build the "
                        "integrators before the first slider move (0: none: a faster start, "
                        "slower first moves; default %(default)s)")  # fmt: skip
    p.add_argument("--tune-results", type=Path, default=None, metavar="DIR",
                   help="saved tune_pd results of the same study, for its landscape and NLP "
                        "optimum (used only if its scenarios equal the study's; default "
                        f"{RESULTS}/<the study's name> in the current directory, e.g. "
                        f"{RESULTS / 'tune_pd'})")  # fmt: skip
    p.add_argument("--save-root", type=Path, default=None, metavar="DIR",
                   help="an existing folder: the page's save writes only inside it, into "
                        "the folder named relative to it (default: the current "
                        "directory)")  # fmt: skip
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    if not 0 <= args.warm_up <= 20:
        raise UsageError(f"--warm-up {args.warm_up}: must be in 0..20")
    if not 0 <= args.port <= 65535:
        raise UsageError(f"--port {args.port}: must be in 0..65535 (0: any free port)")
    given = args.tune_results
    if given is not None and given.exists() and not given.is_dir():
        raise UsageError(f"--tune-results {args.tune_results}: is not a folder")
    save_root = Path.cwd() if args.save_root is None else args.save_root
    if not save_root.is_dir():
        raise UsageError(f"--save-root {save_root}: "
                         + ("is not a folder" if save_root.exists() else "does not exist")
                         + " (name an existing folder)")  # fmt: skip
    save_root = save_root.resolve()
    try:
        import starlette  # noqa: F401
        import uvicorn  # noqa: F401
    except ImportError as err:
        raise UsageError(
            f"the design page needs the optional extra 'design' ({err.name} is missing): "
            "pip install -e '.[design]'"
        ) from None
    import matplotlib

    # this process only serves the page: saves draw figures on worker threads, where an
    # interactive backend would try to open windows
    matplotlib.use("Agg")
    from ehopt.design.server import bind, serve
    from ehopt.design.session import DesignSession
    from ehopt.tuning.study_file import StudyError, default_study, load_study

    try:
        study = load_study(args.study) if args.study is not None else default_study()
    except StudyError as err:
        raise UsageError(f"--study {args.study}: {err}") from None
    try:
        sock = bind(args.port)
    except OSError as err:
        raise UsageError(f"--port {args.port}: cannot listen on 127.0.0.1:{args.port} "
                         f"({err.strerror or err})") from None  # fmt: skip
    tune_results = RESULTS / study.name if args.tune_results is None else args.tune_results
    tune_results = tune_results if tune_results.is_dir() else None
    session = DesignSession(study, quick=args.quick, tune_results=tune_results)
    print(f"ehopt design: study {study.name} ({study.source}); "
          + (f"saved results {session.saved_source}" if session.saved_source
             else "no matching saved tune results: the landscape is computed here"),
          flush=True)  # fmt: skip
    print(f"ehopt design: saves go into folders under {save_root}", flush=True)
    print("ehopt design: building the integrators ...", flush=True)
    print(f"ehopt design: ready after {session.warm_up(args.warm_up):.1f} s", flush=True)
    stopped = serve(session, sock, save_root=save_root, open_browser=not args.no_browser,
                    say=lambda text: print(text, flush=True))  # fmt: skip
    print(f"ehopt design: stopped ({stopped})", flush=True)
    return 0
