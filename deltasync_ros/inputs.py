"""The validation layer for everything a user hands us: files, YAML, numbers and sizes.

Input is hostile until checked. Files are read only when they are regular files below a stated
size; YAML is composed with a bounded depth, a bounded expansion of aliases and no duplicate
keys; numbers must be finite and inside a stated range; sizes (agents, edges, steps) have stated
limits that are checked before anything is allocated. Error messages echo at most a bounded,
escaped excerpt of what they found (``shown``).
"""

from __future__ import annotations

import errno
import math
import os
import reprlib
import stat

import yaml
from yaml.composer import Composer
from yaml.constructor import SafeConstructor
from yaml.events import AliasEvent, MappingStartEvent, SequenceStartEvent
from yaml.nodes import MappingNode, SequenceNode
from yaml.resolver import Resolver

from deltasync_ros.errors import InputError, one_line

# -- stated limits ---------------------------------------------------------------------------
MAX_SCENARIO_BYTES = 8 << 20  # a scenario file (an x0 for 100 000 agents is ~4 MB)
MAX_TABLE_BYTES = 64 << 20  # a disturbance table (CSV)
MAX_YAML_DEPTH = 32  # a scenario needs 5 levels (document, section, matrix, row, entry)
MAX_YAML_NODES = 2_000_000  # nodes after expanding every alias
MAX_YAML_ALIASES = 10_000
MAX_MODEL_ORDER = 50  # n, and m, p, q: the assumption checks are O(n^4), the collaborative
# kernel's Lyapunov solve is n^2 x n^2 (n = 60 takes ~8 s to check here)
MAX_AGENTS = 100_000  # N
MAX_EDGES = 2_000_000  # directed edges of the communication graph
MAX_STEPS = 10_000_000  # communication steps t_final / dt
MAX_SUBSTEPS = 10_000  # RK4 sub-steps per communication step
MAX_RK4_STEPS = 100_000_000  # steps * substeps
MAX_MAGNITUDE = 1e12  # any number of a scenario: |x| <= 1e12
MIN_POSITIVE = 1e-12  # a quantity that must be > 0 (d, delta, dt, eta, ...): x >= 1e-12
MAX_SEED = 2**64 - 1

_REPR = reprlib.Repr()
_REPR.maxstring = 40
_REPR.maxother = 40
_REPR.maxlist = _REPR.maxtuple = _REPR.maxdict = _REPR.maxset = 4
_REPR.maxlevel = 2
_REPR.maxlong = 40


def shown(value) -> str:
    """A bounded, one-line repr of a user-given value (long and nested values elided)."""
    try:
        return _REPR.repr(value)
    except Exception:  # a value whose repr fails is still shown as something
        return f"<{type(value).__name__}>"


def shown_path(path) -> str:
    """A path as typed, unless it has control characters or is long: then a bounded repr."""
    text = os.fsdecode(path) if isinstance(path, (bytes, os.PathLike)) else str(path)
    if len(text) <= 200 and text.isprintable():
        return text
    return _REPR.repr(text) if len(text) > 200 else repr(text)


# -- numbers ----------------------------------------------------------------------------------


def finite_number(value, path: str, *, low: float | None = None, high: float | None = None,
                  positive: bool = False, error=InputError) -> float:
    """``value`` as a float, refused unless finite and in range (every bound stated).

    ``positive`` asks for x >= MIN_POSITIVE; magnitudes above MAX_MAGNITUDE are always refused
    unless ``high`` says otherwise.
    """
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise error(f"{path}: expected a number, found {shown(value)}")
    try:
        number = float(value)
    except OverflowError:
        number = math.inf
    if not math.isfinite(number):
        raise error(f"{path}: expected a finite number, found {shown(value)}")
    top = MAX_MAGNITUDE if high is None else high
    bottom = -MAX_MAGNITUDE if low is None else low
    if positive:
        bottom = max(bottom, MIN_POSITIVE)
    if not bottom <= number <= top:
        raise error(f"{path}: expected a number in [{bottom:g}, {top:g}], found {number:g}")
    return number


# -- files ------------------------------------------------------------------------------------

_KINDS = ((stat.S_ISDIR, "a folder"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISFIFO, "a FIFO"),
          (stat.S_ISSOCK, "a socket"))


def _os_reason(exc: OSError) -> str:
    reasons = {
        errno.ENOENT: "no such file",
        errno.ENAMETOOLONG: "file name too long",
        errno.ENOTDIR: "a component of the path is not a folder",
        errno.EACCES: "permission denied",
        errno.ELOOP: "too many levels of symbolic links",
        errno.EISDIR: "is a folder",
    }
    return reasons.get(exc.errno, exc.strerror or type(exc).__name__)


def _kind_of(mode: int) -> str:
    for test, name in _KINDS:
        if test(mode):
            return name
    return "not a regular file"


def read_input_file(path, what: str, max_bytes: int, *, error=InputError) -> bytes:
    """The bytes of a regular file of at most ``max_bytes``, checked before it is read.

    Devices (/dev/zero), FIFOs, sockets and folders are refused without reading; the file is
    opened non-blocking (a FIFO cannot stall the open) and checked again on its descriptor.
    """
    where = shown_path(path)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise error(f"{where}: no such {what} file") from None
    except OSError as exc:
        raise error(f"{where}: cannot read the {what}: {_os_reason(exc)}") from None
    except ValueError:  # an embedded NUL
        raise error(f"{where}: cannot read the {what}: invalid path") from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise error(f"{where}: cannot read the {what}: {_kind_of(info.st_mode)}, "
                        f"expected a regular file")
        if info.st_size > max_bytes:
            raise error(f"{where}: the {what} is {info.st_size / 2**20:.1f} MiB; the limit is "
                        f"{max_bytes / 2**20:g} MiB")
        chunks, total = [], 0
        while True:
            chunk = os.read(fd, min(1 << 20, max_bytes + 1 - total))
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
            if total > max_bytes:  # it grew while we read it
                raise error(f"{where}: the {what} is above the limit of "
                            f"{max_bytes / 2**20:g} MiB")
        return b"".join(chunks)
    except OSError as exc:
        raise error(f"{where}: cannot read the {what}: {_os_reason(exc)}") from None
    finally:
        os.close(fd)


def decode_text(data: bytes, where: str, what: str, *, error=InputError) -> str:
    """UTF-8 text, or one line naming the offset of the first bad byte."""
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise error(f"{where}: the {what} is not UTF-8 text (byte 0x{data[exc.start]:02x} at "
                    f"offset {exc.start})") from None


def read_text_file(path, what: str, max_bytes: int, *, error=InputError) -> str:
    """``read_input_file`` decoded as UTF-8."""
    data = read_input_file(path, what, max_bytes, error=error)
    return decode_text(data, shown_path(path), what, error=error)


# -- YAML -------------------------------------------------------------------------------------


class YamlLimitError(yaml.YAMLError):
    """A YAML document above a stated limit, or with a duplicate key."""

    def __init__(self, problem: str, mark=None):
        super().__init__(problem)
        self.problem = problem
        self.problem_mark = mark


try:  # libyaml's parser, when PyYAML has it: ~10x faster than the pure-Python one
    from yaml.cyaml import CParser as _Parser

    def _init_parser(loader, stream):
        _Parser.__init__(loader, stream)

    _BASES: tuple = (_Parser,)
except ImportError:  # pragma: no cover - depends on how PyYAML was built
    from yaml.parser import Parser
    from yaml.reader import Reader
    from yaml.scanner import Scanner

    def _init_parser(loader, stream):
        Reader.__init__(loader, stream)
        Scanner.__init__(loader)
        Parser.__init__(loader)

    _BASES = (Reader, Scanner, Parser)


class BoundedLoader(*_BASES, Composer, SafeConstructor, Resolver):
    """PyYAML's safe loader with the composer in Python and every limit enforced.

    Depth is checked before descending (no RecursionError); each alias adds the expanded size
    of its target to a running total, so a "billion laughs" is refused at composition time;
    a mapping with a key given twice is refused when it is constructed.
    """

    def __init__(self, stream):
        _init_parser(self, stream)
        Composer.__init__(self)
        SafeConstructor.__init__(self)
        Resolver.__init__(self)
        self._depth = 0
        self._aliases = 0
        self._expanded = 0
        self._sizes: dict[int, int] = {}

    # the Python composer, also on top of libyaml's events
    check_node = Composer.check_node
    get_node = Composer.get_node
    get_single_node = Composer.get_single_node
    compose_document = Composer.compose_document
    compose_scalar_node = Composer.compose_scalar_node
    compose_sequence_node = Composer.compose_sequence_node
    compose_mapping_node = Composer.compose_mapping_node

    def _size(self, node) -> int:
        known = self._sizes.get(id(node))
        if known is not None:
            return known
        size = 1
        if isinstance(node, SequenceNode):
            size += sum(self._size(child) for child in node.value)
        elif isinstance(node, MappingNode):
            size += sum(self._size(k) + self._size(v) for k, v in node.value)
        self._sizes[id(node)] = size
        return size

    def compose_node(self, parent, index):
        event = self.peek_event()
        if isinstance(event, AliasEvent):
            self._aliases += 1
            if self._aliases > MAX_YAML_ALIASES:
                raise YamlLimitError(f"more than {MAX_YAML_ALIASES} aliases", event.start_mark)
            node = Composer.compose_node(self, parent, index)
            self._count(self._size(node), event.start_mark)
            return node
        nested = isinstance(event, (SequenceStartEvent, MappingStartEvent))
        if nested:
            self._depth += 1
            if self._depth > MAX_YAML_DEPTH:
                raise YamlLimitError(f"nested deeper than {MAX_YAML_DEPTH} levels",
                                     event.start_mark)
        else:
            self._count(1, event.start_mark)
        try:
            node = Composer.compose_node(self, parent, index)
        finally:
            if nested:
                self._depth -= 1
        if nested:
            self._count(1, event.start_mark)
        return node

    def _count(self, size: int, mark) -> None:
        self._expanded += size
        if self._expanded > MAX_YAML_NODES:
            raise YamlLimitError(
                f"more than {MAX_YAML_NODES} values once aliases are expanded", mark)

    def construct_mapping(self, node, deep=False):
        if isinstance(node, MappingNode):
            self.flatten_mapping(node)
            seen: dict = {}
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue
                key = self.construct_object(key_node, deep=True)
                try:
                    first = seen.setdefault(key, key_node)
                except TypeError:
                    raise YamlLimitError(f"a key that is not a scalar ({shown(key)})",
                                         key_node.start_mark) from None
                if first is not key_node:
                    raise YamlLimitError(
                        f"duplicate key {shown(key)} (first given at line "
                        f"{first.start_mark.line + 1})", key_node.start_mark)
        return SafeConstructor.construct_mapping(self, node, deep=deep)


def load_yaml(text: str, where: str, *, error=InputError):
    """The one YAML document in ``text``, with every limit of ``BoundedLoader``.

    Raises ``error`` with one line: where, the line and column, and the problem.
    """
    loader = BoundedLoader(text)
    try:
        return loader.get_single_data()
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or "syntax error"
        raise error(f"{where}: not valid YAML{at}: {one_line(problem, 160)}") from None
    except (ValueError, OverflowError) as exc:  # e.g. an integer of more than 4300 digits
        raise error(f"{where}: not valid YAML: {one_line(exc, 160)}") from None
    except RecursionError:  # pragma: no cover - the depth limit comes first
        raise error(f"{where}: not valid YAML: nested too deeply") from None
    finally:
        loader.dispose()
