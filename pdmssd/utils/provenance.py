"""Which code produced a result: the git commit of the checkout the package runs from.

Checkpoints store it (``pdmssd.train.checkpoint.code_version``) and the benchmark scripts write it into their
records and reports; both ask :func:`git_head`, so the two never disagree about the same checkout.
"""
import os
import subprocess

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

__all__ = ['git_head', 'git_commit']


def git_head(digits=7):
    """``(commit hash shortened to digits, dirty)`` of the checkout holding this package; ``dirty`` is True when
    tracked files have uncommitted changes. None outside a git checkout (or without git)."""
    try:
        head = subprocess.run(['git', '-C', REPO, 'rev-parse', f'--short={digits}', 'HEAD'], capture_output=True,
                              text=True, timeout=10)
        if head.returncode != 0 or not head.stdout.strip():
            return None
        dirty = subprocess.run(['git', '-C', REPO, 'status', '--porcelain', '--untracked-files=no'],
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return head.stdout.strip(), bool(dirty)
    except (OSError, subprocess.SubprocessError):
        return None


def git_commit():
    """``'<short commit>'``, with ``' (with uncommitted changes)'`` when the checkout is dirty; ``'unknown'``
    outside a git checkout."""
    head = git_head()
    if head is None:
        return 'unknown'
    return head[0] + (' (with uncommitted changes)' if head[1] else '')
