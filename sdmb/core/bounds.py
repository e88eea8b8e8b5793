"""The limits params.yaml and the command line keep: every seed, count and size below a stated maximum
(the constants below, which the schema's types carry), and the file's shape bounded before any schema,
merge or digest walks it: YAML aliases that repeat at most `MAX_REPEATED` values, no nesting deeper
than `MAX_NESTING`, no chain of `base:` longer than `MAX_BASE_DEPTH`.

PyYAML builds an alias (`*name`) as a second reference to the anchored object, so ten lists of nine
aliases each load in milliseconds and then cost 9^10 steps to whatever walks them (pydantic, deep
copies, the settings digest). Snakemake loads params.yaml itself (its `configfile:`), so `check_shape`
reads the loaded object rather than the text: a list or mapping reached a second time is an alias,
and what it repeats is counted from each object's size, measured once, never by expanding it. A few
small aliases (the repository's `train: *fp32`) pass; a bomb is refused at the key path where the
repeated values pass the cap. An alias of a plain value cannot grow, and merge keys (`<<: *name`)
copy the anchored keys into a new mapping; neither is counted.

`load_yaml` is sdmb's own reader of the file: PyYAML's composer recurses once per level of nesting and
its merge keys copy their entries once per use (a chain of merges of merges grows exponentially), so
the loader bounds the depth while it composes and keeps one entry per key at each merge.
"""

from __future__ import annotations

import re
from typing import Any

import yaml

from sdmb.core.errors import UserError

# Upper bounds: what a value can sensibly be, so that none reaches numpy, torch or a loop as 10^23 (the
# schema's types, sdmb/core/schema.py, carry them; the command line's seeds too).
SEED_LIMIT = 2**32  # seeds lie in [0, 2^32): numpy's global seed (np.random.seed) takes no more
MAX_COUNT = 10**9  # any count (steps, episodes, units, layers): the paper's longest is 1M steps
MAX_BATCH = 65_536  # a training batch, in samples or windows (the reference configs use 64 to 256)
MAX_LIST = 1_000  # a profile's tasks, methods (listed and swept) or seeds: its runs are their product
MAX_BOOTSTRAP = 100_000  # bootstrap resamples of a table's scores (held in memory at once)
MAX_BASE_DEPTH = 16  # profiles in a chain of `base:` (sdmb/pipeline/config.py); the repository's longest is 2 (mujoco-next)
MAX_NESTING = 32  # levels of mappings and lists; the repository's params.yaml uses 10
MAX_REPEATED = 10_000  # values that aliases of lists and mappings repeat, all together; the repository's repeat 8
PLAIN_KEY = re.compile(r"[\w@.+=-]+")  # a key messages name as it is: settings, profiles, methods and their variants
WRITE_IT_OUT = "write the value out in full instead of repeating it with `*name`"


def check_shape(settings: Any, where: str = "") -> None:
    """Refuse aliases that repeat more than MAX_REPEATED values, or nesting below MAX_NESTING levels.

    Linear and iterative: each list and mapping is measured once, then met in document order, so the
    key path named is where an alias is used (its anchor was met first)."""
    sizes = _measure(settings, where)
    repeated = 0
    pending = [(settings, where, 0)]
    seen: set[int] = set()
    while pending:
        value, path, depth = pending.pop()
        if not isinstance(value, (dict, list)):
            continue
        count, height = sizes[id(value)]
        if depth + (height if id(value) in seen else 1) > MAX_NESTING:  # an alias nests all it repeats here
            raise UserError(f"{path}: settings nest more than {MAX_NESTING} levels deep here; "
                            "flatten them (params.yaml needs only a few levels).")
        if id(value) in seen:  # an alias: it repeats `count` values without holding them
            repeated += count
            if repeated > MAX_REPEATED:
                raise UserError(f"{path}: YAML aliases repeat more than {MAX_REPEATED:,} values by here, which can "
                                f"expand without limit; {WRITE_IT_OUT}.")
            continue
        seen.add(id(value))
        pending.extend(reversed([(child, key_path(path, key), depth + 1) for key, child in _items(value)]))


def _measure(settings: Any, where: str) -> dict[int, tuple[int, int]]:
    """id -> (values it holds, counted through aliases; levels of nesting) of each list and mapping,
    each measured once after its children (an iterative post-order walk)."""
    sizes: dict[int, tuple[int, int]] = {}
    open_: set[int] = set()  # started, children not yet measured: meeting one again is a cycle
    pending = [(settings, where, False)]
    while pending:
        value, path, children_measured = pending.pop()
        if not isinstance(value, (dict, list)) or (id(value) in sizes and not children_measured):
            continue
        if children_measured:
            children = [sizes.get(id(child), (1, 0)) for _, child in _items(value)]
            sizes[id(value)] = (1 + sum(c for c, _ in children), 1 + max((h for _, h in children), default=0))
            open_.discard(id(value))
            continue
        if id(value) in open_:
            raise UserError(f"{path}: a YAML alias here refers to the list or mapping that holds it; {WRITE_IT_OUT}.")
        open_.add(id(value))
        pending.append((value, path, True))
        pending.extend((child, key_path(path, key), False) for key, child in _items(value))
    return sizes


def _items(value: dict | list):
    return value.items() if isinstance(value, dict) else enumerate(value)


def key_path(path: str, key: Any) -> str:
    """`a.b[0].c`: how messages name a key below `path`; a key that is not a plain name (a newline, a
    space, a colon) is quoted, so that the message stays one line and says where the key ends."""
    if isinstance(key, int) and not isinstance(key, bool):
        return f"{path}[{key}]"
    name = key if isinstance(key, str) and PLAIN_KEY.fullmatch(key) else repr(key)
    return f"{path}.{name}" if path else name


def load_yaml(text: str, name: str) -> Any:
    """`text` read by PyYAML's safe loader with the composer's depth bounded and merges kept linear."""
    loader = _BoundedLoader(text)
    loader.file_name = name
    try:
        return loader.get_single_data()
    except RecursionError:  # a chain of hundreds of merge keys, each merging the one before
        raise UserError(f"{name} chains merge keys (`<<: *name`) hundreds deep; {WRITE_IT_OUT}.") from None
    finally:
        loader.dispose()


class _BoundedLoader(yaml.SafeLoader):
    """SafeLoader that refuses nesting past MAX_NESTING while composing and dedupes merged keys."""

    depth = 0
    file_name = "params.yaml"

    def compose_node(self, parent, index):
        self.depth += 1
        try:
            if self.depth > MAX_NESTING + 1:  # a plain value below the deepest list or mapping is a node too
                line = self.peek_event().start_mark.line + 1
                raise UserError(f"{self.file_name} nests settings more than {MAX_NESTING} levels deep near line {line}; "
                                "flatten them (params.yaml needs only a few levels).")
            return super().compose_node(parent, index)
        finally:
            self.depth -= 1

    def flatten_mapping(self, node):
        """A merge key's entries, one per key: a merge of merges stays the size of its keys. Each key keeps
        its first place and its last value, as the mapping PyYAML builds from the repeated entries would."""
        super().flatten_mapping(node)
        entries: dict[Any, tuple] = {}
        for key_node, value_node in node.value:
            key = (key_node.tag, key_node.value) if isinstance(key_node, yaml.ScalarNode) else id(key_node)
            entries[key] = (entries[key][0] if key in entries else key_node, value_node)
        node.value = list(entries.values())
