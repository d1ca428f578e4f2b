"""What every command line in tools/ shares: validated argument types and one error style.

Bad arguments are refused by argparse (exit 2, one ``error:`` line naming the flag). An error while running prints
one ``error: <message>`` line on stderr and exits 1; ``--debug`` (or ``PDMSSD_DEBUG=1``) shows the traceback instead.
"""
import argparse
import math
import os
import sys

__all__ = ['finite_float', 'score_threshold', 'positive_int', 'non_negative_int', 'keep_count', 'run_tag',
           'add_debug_flag', 'run_main']


def _number(text, kind):
    try:
        return kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r} is not a{"n integer" if kind is int else " number"}') from None


def finite_float(text):
    """A float that is not nan / inf (argparse type)."""
    value = _number(text, float)
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f'{text!r}: must be a finite number')
    return value


def score_threshold(text):
    """A detection score threshold: a finite float in [0, 1] (our scores are sigmoid outputs; nan would drop every
    box and a value above 1 every box but none with a word)."""
    value = finite_float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f'{text!r}: a score threshold must lie in [0, 1]')
    return value


def positive_int(text):
    """An integer >= 1 (a count of frames, steps, epochs, ...)."""
    value = _number(text, int)
    if value < 1:
        raise argparse.ArgumentTypeError(f'{text!r}: must be a positive integer')
    return value


def non_negative_int(text):
    """An integer >= 0 (e.g. data-loader workers, warm-up batches)."""
    value = _number(text, int)
    if value < 0:
        raise argparse.ArgumentTypeError(f'{text!r}: must be an integer >= 0')
    return value


def keep_count(text):
    """How many checkpoints to keep: a positive integer, or -1 for all of them (0 would keep none, which is never
    what is meant)."""
    value = _number(text, int)
    if value < 1 and value != -1:
        raise argparse.ArgumentTypeError(f'{text!r}: give a positive number of checkpoints to keep, or -1 to keep '
                                         f'all of them')
    return value


def run_tag(text):
    """``--extra_tag``: a folder name inside ``<output_dir>/<cfg name>/`` (see
    :func:`pdmssd.train.runs.check_run_tag`)."""
    from pdmssd.train.runs import check_run_tag
    try:
        return check_run_tag(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err).split(': ', 1)[1]) from None


def add_ckpt_imports_flag(parser):
    parser.add_argument('--allow_ckpt_imports', action='store_true',
                        help="without --cfg_file: import the CUSTOM_IMPORTS modules the checkpoint's config names; "
                             'this runs their code, so only for a checkpoint you trust (default: refuse, naming them)')
    return parser


def add_debug_flag(parser):
    parser.add_argument('--debug', action='store_true',
                        help='on an error, show the full traceback instead of one "error:" line')
    return parser


def run_main(main, argv=None):
    """``sys.exit(main(argv))`` with the tools' error style: an exception becomes one ``error: ...`` line (the
    message of our own errors names the file / flag and the problem; any other exception is shown with its type),
    exit status 1; Ctrl-C exits 130 quietly. With ``--debug`` in ``argv`` or ``PDMSSD_DEBUG=1`` the exception
    propagates with its traceback."""
    argv = sys.argv[1:] if argv is None else list(argv)
    debug = '--debug' in argv or os.environ.get('PDMSSD_DEBUG', '') == '1'
    try:
        code = main(argv)
    except SystemExit:
        raise
    except KeyboardInterrupt:
        if debug:
            raise
        print('interrupted', file=sys.stderr)
        code = 130
    except Exception as err:  # noqa: BLE001 - the one place where any error becomes the one-line report
        if debug:
            raise
        from pdmssd.config import ConfigError
        from pdmssd.train.checkpoint import CheckpointError, ResumeError
        from pdmssd.train.runs import RunLockError
        ours = (ConfigError, CheckpointError, ResumeError, RunLockError, OSError, ValueError)
        text = str(err).strip() or type(err).__name__
        if not isinstance(err, ours):   # not a bad input we report ourselves: keep the type, point to --debug
            text = f'{type(err).__name__}: {text} (run again with --debug for the traceback)'
        print(f'error: {text}', file=sys.stderr)
        code = 1
    sys.exit(code)
