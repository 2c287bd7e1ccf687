"""YAML files of the package (calibration, mounting): atomic write, read with located errors."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

# PyYAML is imported where a file is read or written, not with this module: a command that
# reads none (``wimu process`` without calibration or mounting files) does not pay for it


def write_atomic(path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically: a temp file in the same folder, fsync,
    os.replace, then fsync of the folder (where the platform allows it)."""
    path = Path(path)
    # made if missing: a node writes these on a service call mid-session, where refusing
    # would lose the capture (bags and figures refuse a missing folder instead)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f'.{path.name}.', suffix='.tmp', dir=path.parent)
    try:
        with os.fdopen(fd, 'w', encoding='utf-8') as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    try:
        dfd = os.open(path.parent, os.O_RDONLY)
    except OSError:
        return path
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)
    return path


def dump(data: Any) -> str:
    """``data`` as the package's YAML files hold it (block style for mappings, flow for lists)."""
    import yaml
    return yaml.safe_dump(data, sort_keys=False, default_flow_style=None)


def ensure_folder(folder, create: bool = True) -> Path:
    """``folder`` as an output folder: its parent must exist (no folders made from the root
    up on a typo); the folder itself is made when ``create``. Raises FileNotFoundError."""
    folder = Path(folder)
    if folder.is_dir():
        return folder
    if not create or not folder.absolute().parent.is_dir():
        missing = folder if not create else folder.absolute().parent
        raise FileNotFoundError(f'{folder}: folder {missing} does not exist (create it first)')
    folder.mkdir()
    return folder


def read(path, error: type[Exception]) -> Any:
    """The parsed YAML of ``path``; ``error`` (naming the file, and line and column
    of a syntax error) when it cannot be read or parsed."""
    import yaml
    path = str(path)
    try:
        with open(path, encoding='utf-8') as fh:
            return yaml.safe_load(fh)
    except OSError as exc:
        raise error(f'{path}: cannot read: {exc.strerror}') from None
    except UnicodeDecodeError as exc:
        raise error(f'{path}: not a text file (byte {exc.start} is not UTF-8)') from None
    except (ValueError, RecursionError) as exc:  # a YAML value its constructor refuses
        raise error(f'{path}: not valid YAML: {exc}') from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, 'problem_mark', None)
        where = f' at line {mark.line + 1}, column {mark.column + 1}' if mark else ''
        why = getattr(exc, 'problem', None) or ' '.join(str(exc).split())
        raise error(f'{path}: not valid YAML{where}: {why}') from None
