"""The one action rule of simeval's environments: an action is a member of the action space, or a ValueError.

Both `simeval/Highway-v0` (through `CheckedAction`) and `simeval/NuScenesReplay-v0` (in `advance`) call
`checked_action` before their state changes. The conversion is safe, never lossy:
- Discrete: an integer -- int, a numpy integer scalar or a 0-d integer array; no float (2.7 would truncate, 0.5
  round to 0), no string ("1"), no bool (True is an int in Python, not a choice of a menu);
- Box: real numbers (ints or floats, lists or arrays) of the space's shape, finite and within the bounds once cast
  to the space's dtype; no string, complex number, bool, None or object. Values outside the bounds are refused, not
  clipped (clipping hid 1e308 in one env while the other refused it): a policy that saturates says so, e.g. with
  gymnasium's `ClipAction` wrapper; stable-baselines3 clips its Box actions to the bounds itself.
"""
from __future__ import annotations

import numbers

import numpy as np
from gymnasium import spaces

REAL_KINDS = "iuf"  # numpy dtype kinds of real numbers: signed, unsigned, floating (b, c, U, S, O are refused)


def _refuse(action, space: spaces.Space, why: str) -> ValueError:
    text = repr(action)
    if len(text) > 200:
        text = text[:200] + "..."
    return ValueError(f"action {text} is not in the action space {space}: {why}")


def _is_real(x) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, (bool, np.bool_))


def _discrete(action, space: spaces.Discrete) -> int:
    if isinstance(action, np.ndarray) and action.ndim == 0:
        value = action[()]
    else:
        value = action
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise _refuse(action, space, "a Discrete action is an integer (int, numpy integer scalar or 0-d integer "
                                     "array)")
    choice = int(value)
    if not space.contains(np.int64(choice)):
        raise _refuse(action, space, f"choose one of {space.start} .. {space.start + space.n - 1}")
    return choice


def _box(action, space: spaces.Box) -> np.ndarray:
    if isinstance(action, np.ndarray):
        if action.dtype.kind not in REAL_KINDS:
            raise _refuse(action, space, f"a Box action holds real numbers, not {action.dtype}")
        arr = action
    else:
        try:
            items = np.asarray(action, dtype=object)
        except ValueError as exc:  # ragged nesting
            raise _refuse(action, space, "not an array of real numbers") from exc
        if items.dtype != object or not all(_is_real(x) for x in items.flat):
            raise _refuse(action, space, "a Box action holds real numbers only (no str, complex, bool or None)")
        arr = np.asarray(items.tolist(), dtype=np.float64) if items.ndim else np.float64(items[()])
    if arr.shape != tuple(space.shape):
        raise _refuse(action, space, f"shape {arr.shape}, expected {tuple(space.shape)}")
    if not np.all(np.isfinite(arr)):
        raise _refuse(action, space, "not finite (NaN or inf)")
    with np.errstate(over="ignore"):  # a copy: the env keeps no reference to the caller's array (highway-env's info)
        cast = np.array(arr, dtype=space.dtype)
    if not (np.all(np.isfinite(cast)) and space.contains(cast)):
        raise _refuse(action, space, f"outside the bounds [{space.low.tolist()}, {space.high.tolist()}] "
                                     "(refused, not clipped)")
    return cast


def checked_action(action, space: spaces.Space):
    """`action` as a member of `space` (an int for Discrete, an array of the space's dtype for Box), or ValueError
    naming the space and quoting the action (see the module docstring for the rule)."""
    if action is None:
        raise _refuse(action, space, "None is no action")
    if isinstance(space, spaces.Discrete):
        return _discrete(action, space)
    if isinstance(space, spaces.Box):
        return _box(action, space)
    if not space.contains(action):
        raise _refuse(action, space, "space.contains refuses it")
    return action
