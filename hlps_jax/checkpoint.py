"""Atomic orbax checkpoints of a whole training state (agent, replay buffers, env states, rng).

The state is saved as its flat list of leaves (plus a JSON record that also lists every
leaf's path, e.g. ``.agent.low.actor_params['params']['Dense_0']['kernel']``); restoring needs
a state of the same structure (``jax.eval_shape`` of the init function gives one for free),
refuses one whose leaf shapes or paths differ (two fields of one shape swapped by another
version would otherwise load silently into each other), and rebuilds the pytree from its
treedef. Orbax writes each step into a temporary directory and
renames it when complete, so a kill during a save leaves the previous checkpoint as the
latest one; ``save`` then fsyncs every file and directory of the new step (and the folder
that holds it), so a checkpoint that ``save`` returned from also survives a power loss or a
machine shut down before the page cache reached the disk.
"""

from __future__ import annotations

import os

import jax
import numpy as np
import orbax.checkpoint as ocp


def _key(i: int) -> str:
    return f"leaf_{i:05d}"


PATHS = "_leaf_paths"  # the record's key for the leaf paths (not returned by restore)


def fsync_tree(path: str | os.PathLike) -> None:
    """fsync every file and directory under ``path`` (itself included), then ``path``'s
    parent directory, which records its name."""

    def sync(p: str, directory: bool = False) -> None:
        fd = os.open(p, os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if directory else 0))
        try:
            os.fsync(fd)
        finally:
            os.close(fd)

    # Children before their directory, so each directory is synced after its entries.
    for root, _dirs, files in os.walk(path, topdown=False):
        for name in files:
            sync(os.path.join(root, name))
        sync(root, directory=True)
    sync(os.path.dirname(os.path.abspath(path)), directory=True)


def leaf_paths(tree) -> list[str]:
    """``jax.tree_util.keystr`` of every leaf of ``tree``, in leaf order."""
    return [jax.tree_util.keystr(path) for path, _ in jax.tree_util.tree_flatten_with_path(tree)[0]]


class Checkpointer:
    """``save(step, state, meta)`` / ``restore(like) → (state, meta)`` under ``directory``,
    keeping the ``max_to_keep`` newest steps."""

    def __init__(self, directory: str | os.PathLike, max_to_keep: int = 2, create: bool = True):
        """``create=False`` for a reader (evaluation, ``--init-from``): no empty folder is
        made in a run that has none."""
        self.directory = os.path.abspath(os.fspath(directory))
        # The items' handlers named up front: a manager that has not saved in this process
        # (a resume, an evaluation) can then read a step's metadata (:meth:`_mismatch`);
        # without them orbax warns that it cannot and the layout check is skipped.
        self.manager = ocp.CheckpointManager(
            self.directory,
            item_handlers={
                "state": ocp.StandardCheckpointHandler(),
                "meta": ocp.JsonCheckpointHandler(),
            },
            options=ocp.CheckpointManagerOptions(
                max_to_keep=max_to_keep, enable_async_checkpointing=False, create=create
            ),
        )

    def close(self) -> None:
        """Release orbax's manager (its handlers and their event loop); left to the garbage
        collector, a manager can close its loop late and warn "Event loop is closed"."""
        self.manager.close()

    def __enter__(self) -> Checkpointer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def latest_step(self) -> int | None:
        self.manager.reload()
        return self.manager.latest_step()

    def all_steps(self) -> list[int]:
        self.manager.reload()
        return list(self.manager.all_steps())

    def _mismatch(self, step: int, abstract: dict) -> str:
        """How the arrays saved at ``step`` differ from ``abstract`` (name → shape/dtype),
        in one phrase; ``""`` when they match (or the saved layout cannot be read, which
        the restore itself then reports)."""
        try:
            saved = self.manager.item_metadata(step)["state"].tree
        except Exception:  # noqa: BLE001 - unreadable metadata: let restore name the error
            return ""
        if set(saved) != set(abstract):
            extra = sorted(set(saved) - set(abstract))
            missing = sorted(set(abstract) - set(saved))
            where = f"first saved-only {extra[0]}" if extra else f"first missing {missing[0]}"
            return f"it holds {len(saved)} arrays, this run has {len(abstract)} ({where})"
        for name in sorted(abstract):
            want, got = abstract[name], saved[name]
            if tuple(got.shape) != tuple(want.shape) or np.dtype(got.dtype) != want.dtype:
                return (
                    f"{name} is {tuple(got.shape)} {np.dtype(got.dtype)} there, "
                    f"{tuple(want.shape)} {want.dtype} here"
                )
        return ""

    def save(self, step: int, state, meta: dict) -> None:
        """Write ``state`` (any pytree of arrays) and the JSON-able ``meta`` as ``step``;
        returns when the checkpoint is complete on disk."""
        leaves = jax.tree.leaves(state)
        # One process: host copies. Several: the global arrays themselves, each process
        # writing its own slices (orbax's multi-process checkpointing).
        host = jax.process_count() == 1
        items = {
            _key(i): np.asarray(x) if host else x for i, x in enumerate(leaves) if np.size(x) > 0
        }
        self.manager.save(
            int(step),
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(items),
                meta=ocp.args.JsonSave({**meta, PATHS: leaf_paths(state)}),
            ),
            force=True,
        )
        self.manager.wait_until_finished()
        # Orbax renames the finished step into place but does not fsync it.
        step_dir = os.path.join(self.directory, str(int(step)))
        if os.path.isdir(step_dir):
            fsync_tree(step_dir)

    def restore(self, like, step: int | None = None):
        """Restore ``step`` (default: the latest) into the structure of ``like`` (arrays or
        ``jax.ShapeDtypeStruct`` leaves). Returns ``(state, meta)``."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no checkpoint under {self.directory}")
        leaves, treedef = jax.tree.flatten(like)
        # With several processes ``like`` carries the shardings to restore onto.
        sharded = jax.process_count() > 1
        abstract = {
            _key(i): jax.ShapeDtypeStruct(
                x.shape, x.dtype, sharding=getattr(x, "sharding", None) if sharded else None
            )
            for i, x in enumerate(leaves)
            if np.prod(x.shape) > 0
        }
        mismatch = self._mismatch(step, abstract)
        if mismatch:
            raise ValueError(
                f"checkpoint {step} under {self.directory} does not fit this run's state: "
                f"{mismatch}. The configuration or the version of hlps-jax that wrote it "
                "differs; resume with the same ones, or start a new run directory"
            )
        try:
            restored = self.manager.restore(
                step,
                args=ocp.args.Composite(
                    state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()
                ),
            )
        except (ValueError, OSError, KeyError) as err:  # the layout fits: its files do not
            first = (str(err).strip().splitlines() or [type(err).__name__])[0][:200]
            raise ValueError(
                f"checkpoint {step} under {self.directory} could not be read: its files are "
                "damaged or incomplete; delete that step's directory to resume from the one "
                f"before, or start a new run directory (orbax: {first})"
            ) from err

        def empty(x):
            zeros = np.zeros(x.shape, x.dtype)
            if not sharded:
                return zeros
            return jax.make_array_from_callback(x.shape, x.sharding, lambda idx: zeros[idx])

        values = [
            restored.state[_key(i)] if _key(i) in abstract else empty(x)
            for i, x in enumerate(leaves)
        ]
        for i, (v, x) in enumerate(zip(values, leaves, strict=True)):
            if v.shape != x.shape or v.dtype != x.dtype:
                raise ValueError(
                    f"checkpoint {step} leaf {i} is {v.shape} {v.dtype}, expected "
                    f"{x.shape} {x.dtype}: the run's configuration changed"
                )
        meta = dict(restored.meta)
        saved_paths = meta.pop(PATHS, None)  # None: written before the paths were recorded
        if saved_paths is not None:
            here = leaf_paths(like)
            for i, (a, b) in enumerate(zip(saved_paths, here, strict=True)):
                if a != b:
                    raise ValueError(
                        f"checkpoint {step} under {self.directory} does not fit this run's "
                        f"state: array {i} is {a} there, {b} here. The configuration or the "
                        "version of hlps-jax that wrote it differs; resume with the same "
                        "ones, or start a new run directory"
                    )
        return jax.tree.unflatten(treedef, values), meta


def latest_step(directory: str | os.PathLike) -> int | None:
    """The newest saved step under ``directory``, or ``None`` (also when it does not exist),
    creating nothing."""
    if not os.path.isdir(directory):
        return None
    with Checkpointer(directory, create=False) as reader:
        return reader.latest_step()
