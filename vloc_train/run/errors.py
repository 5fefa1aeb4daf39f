"""One line and a non-zero exit for the user's mistakes, instead of a traceback from deep inside."""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from hydra.errors import HydraException
from omegaconf.errors import OmegaConfBaseException
from vloc_runtime.formats import FormatError
from vloc_runtime.subcommands import CommandError

USER_ERRORS: tuple[type[BaseException], ...] = (CommandError, FormatError, FileNotFoundError, HydraException, OmegaConfBaseException)
EXIT_USER_ERROR = 2


def _user_error_types() -> tuple[type[BaseException], ...]:
    # The data-tools engineer's validator raises its own error type; include it when present.
    try:
        from vloc_train.data.validate import ValidationError  # type: ignore[attr-defined]
    except Exception:
        return USER_ERRORS
    return (*USER_ERRORS, ValidationError)


def _one_line(error: BaseException) -> str:
    text = str(error).strip()
    if isinstance(error, HydraException | OmegaConfBaseException):
        # Hydra's and OmegaConf's messages carry the key and the reason on the first lines.
        lines = [line.strip() for line in text.splitlines() if line.strip()]
        lines = [line for line in lines if not line.startswith(("full_key:", "object_type=", "reference_type="))]
        text = "; ".join(lines[:2])
    cause = error.__cause__ or error.__context__
    if isinstance(error, HydraException) and isinstance(cause, USER_ERRORS) and not isinstance(cause, HydraException):
        text = _one_line(cause)  # instantiate() wraps the constructor's own, clearer error
    return text or type(error).__name__


@contextmanager
def user_errors(prog: str) -> Iterator[None]:
    """Turn user errors raised in the body into ``prog: error: ...`` on stderr and exit 2."""
    try:
        yield
    except _user_error_types() as error:
        print(f"{prog}: error: {_one_line(error)}", file=sys.stderr)
        raise SystemExit(EXIT_USER_ERROR) from None


def check_choice_overrides(prog: str, argv: list[str], config_dir: Path, groups: tuple[str, ...]) -> None:
    """Before Hydra starts: ``group=name`` must name a file configs/<group>/<name>.yaml.

    Hydra's own message for this is several lines plus a hint about HYDRA_FULL_ERROR; here
    it is one line listing the choices. Sweeps (``a,b``) are checked name by name.
    """
    for argument in argv:
        key, sep, value = argument.partition("=")
        key = key.lstrip("+~")
        if not sep or key not in groups or value in ("", "null") or value.startswith(("[", "choice(", "range(", "glob(")):
            continue
        available = sorted(path.stem for path in (config_dir / key).glob("*.yaml"))
        for name in value.split(","):
            if name not in available:
                print(f"{prog}: error: unknown {key} {name!r}; choose from {', '.join(available) or '(none)'}", file=sys.stderr)
                raise SystemExit(EXIT_USER_ERROR)


def run_cli(prog: str, hydra_main: Callable[[], object], argv: list[str], config_dir: Path, groups: tuple[str, ...]) -> int:
    """Console-script wrapper: validate choices, run the Hydra app, return 0 (Hydra exits itself on failure)."""
    check_choice_overrides(prog, argv, config_dir, groups)
    hydra_main()
    return 0
