"""Import brax's base env without its "Failed to import warp" prints (harmless, not ours to show)."""

import contextlib
import io

with contextlib.redirect_stdout(io.StringIO()):
    from brax.envs.base import Env, State  # noqa: F401
