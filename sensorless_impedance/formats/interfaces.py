"""Message definitions and type hashes of the installed ROS interface packages (no ROS import).

Every ROS 2 interface package installs, under ``PREFIX/share/PKG/msg/``, the ``Name.msg`` file
of each message and ``Name.json``, its type description with ``type_hashes`` (RIHS01 hashes of
the type and of each type it uses). The prefixes searched are those of ``AMENT_PREFIX_PATH``
(set by a sourced ROS installation), then the Python environment's own prefix (``sys.prefix``,
where the ROS wheels of a virtual environment install their ``share/``).

From these files this module gives, for a type name ``pkg/msg/Name``:

- :func:`ros2msg_schema`: the MCAP schema text that ``ros2 bag record -s mcap`` stores
  (encoding ``ros2msg``): the type's .msg file, then for each type it depends on (depth first;
  the dependencies of one file in sorted order; each type once) a line of 80 ``=``, a line
  ``MSG: pkg/Name`` and that type's .msg file;
- :func:`type_hash`: the RIHS01 type-description hash that rosbag2 stores as
  ``type_description_hash`` (metadata.yaml) and ``topic_type_hash`` (MCAP channel metadata);
- :func:`installed_types`: a rosbags typestore of the installed definitions, whose generated
  CDR (de)serialisers read any installed type and give the exact length of a CDR message
  (:meth:`InstalledTypes.cdr_length`).
"""

from __future__ import annotations

import functools
import json
import os
import sys
from pathlib import Path

#: Primitive field types of the .msg language (no definition file of their own).
PRIMITIVE_TYPES = frozenset(
    {
        "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
        "int32", "uint32", "int64", "uint64", "string", "wstring",
    }
)
_DELIMITER = "=" * 80


class UnknownTypeError(ValueError):
    """A message type whose definition is not installed (or a malformed type name)."""


def normalise_type(name: str) -> str:
    """'pkg/Name' (ROS 1 style, as some writers name schemas) -> 'pkg/msg/Name'; a name that
    already has three parts is returned unchanged."""
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


def split_type(msg_type: str) -> tuple[str, str]:
    """('pkg', 'Name') of 'pkg/msg/Name' (or of 'pkg/Name').

    Raises:
        UnknownTypeError: the name is not of that form.
    """
    parts = normalise_type(msg_type).split("/") if isinstance(msg_type, str) else []
    if len(parts) != 3 or parts[1] != "msg" or not all(parts):
        raise UnknownTypeError(f"not a message type name 'pkg/msg/Name': {msg_type!r}")
    return parts[0], parts[2]


def share_prefixes() -> list[Path]:
    """Install prefixes searched for ``share/PKG/msg``, in order."""
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    prefixes.append(sys.prefix)
    return [Path(p) for p in dict.fromkeys(prefixes)]


@functools.cache
def _definition_file(package: str, name: str, suffix: str) -> Path | None:
    for prefix in share_prefixes():
        path = prefix / "share" / package / "msg" / f"{name}{suffix}"
        if path.is_file():
            return path
    return None


def msg_file(msg_type: str) -> Path:
    """The installed ``Name.msg`` of ``msg_type``.

    Raises:
        UnknownTypeError: no such file under any prefix of :func:`share_prefixes`.
    """
    package, name = split_type(msg_type)
    path = _definition_file(package, name, ".msg")
    if path is None:
        raise UnknownTypeError(
            f"message type {normalise_type(msg_type)!r} is not installed: no "
            f"share/{package}/msg/{name}.msg under {[str(p) for p in share_prefixes()]}"
        )
    return path


def is_installed(msg_type: str) -> bool:
    """Whether the .msg definition of ``msg_type`` is installed."""
    try:
        msg_file(msg_type)
    except UnknownTypeError:
        return False
    return True


def _field_type(line: str) -> str | None:
    """The type of the field (or constant) declared on a .msg line, None for no declaration."""
    code = line.split("#", 1)[0].strip()
    if not code:
        return None
    word = code.split()[0]
    for mark in ("[", "<="):  # array suffix, bounded string
        word = word.split(mark, 1)[0]
    return word


def msg_dependencies(text: str, package: str) -> list[str]:
    """The non-primitive field types of a .msg text, as sorted ``pkg/Name`` (a bare ``Name``
    is of ``package``)."""
    deps = set()
    for line in text.splitlines():
        word = _field_type(line)
        if word is None or word in PRIMITIVE_TYPES:
            continue
        deps.add(word if "/" in word else f"{package}/{word}")
    return sorted(deps)


@functools.cache
def ros2msg_schema(msg_type: str) -> str:
    """The ros2msg schema text of ``msg_type`` (see the module docstring).

    Raises:
        UnknownTypeError: the type or one of its dependencies is not installed.
    """
    seen: set[str] = set()

    def append(pkg_name: str) -> str:
        package = pkg_name.split("/")[0]
        text = msg_file(pkg_name).read_text(encoding="utf-8")
        parts = [text]
        for dep in msg_dependencies(text, package):
            if dep not in seen:
                seen.add(dep)
                parts.append(f"\n{_DELIMITER}\nMSG: {dep}\n{append(dep)}")
        return "".join(parts)

    package, name = split_type(msg_type)
    return append(f"{package}/{name}")


@functools.cache
def type_hash(msg_type: str) -> str:
    """The RIHS01 type-description hash of ``msg_type``, from its installed ``Name.json``.

    Raises:
        UnknownTypeError: no type description installed, or it lists no hash of the type.
    """
    package, name = split_type(msg_type)
    full = f"{package}/msg/{name}"
    path = _definition_file(package, name, ".json")
    if path is None:
        raise UnknownTypeError(f"no installed type description share/{package}/msg/{name}.json")
    try:
        hashes = json.loads(path.read_text(encoding="utf-8"))["type_hashes"]
        return next(h["hash_string"] for h in hashes if h["type_name"] == full)
    except (ValueError, KeyError, TypeError, StopIteration) as err:
        raise UnknownTypeError(f"{path}: no RIHS01 hash of {full} ({err!r})") from err


class InstalledTypes:
    """A rosbags typestore of message definitions, filled on first use of each type.

    Args:
        schemas: a function of a type name giving its ros2msg schema text (default: the
            installed definitions, :func:`ros2msg_schema`).
    """

    def __init__(self, schemas=ros2msg_schema) -> None:
        from rosbags.typesys import Stores, get_typestore

        self._schemas = schemas
        self.store = get_typestore(Stores.EMPTY)
        self._msgdefs: dict[str, object] = {}

    def msgdef(self, msg_type: str):
        """The rosbags ``Msgdef`` of ``msg_type`` (its generated CDR functions and class).

        Raises:
            UnknownTypeError: the definition is not available or does not parse.
        """
        found = self._msgdefs.get(msg_type)
        if found is not None:
            return found
        from rosbags.typesys import get_types_from_msg

        full = normalise_type(msg_type)
        try:
            types = get_types_from_msg(self._schemas(full), full)
            self.store.register({k: v for k, v in types.items()
                                 if k not in self.store.fielddefs})
            found = self.store.get_msgdef(full)
        except UnknownTypeError:
            raise
        except Exception as err:  # rosbags' parser and code generator errors
            raise UnknownTypeError(f"cannot build a decoder of {full}: {err}") from err
        self._msgdefs[msg_type] = found
        return found

    def deserialize(self, data: bytes, msg_type: str, *, strict: bool = False):
        """The message object (rosbags dataclass) of CDR little-endian ``data``.

        Args:
            strict: reject bytes after the message beyond the 0-3 padding bytes the
                encapsulation options declare.

        Raises:
            ValueError: bad encapsulation, truncated or malformed message, trailing bytes.
        """
        message, end = self._read(data, msg_type)
        if strict and len(data) - end > (data[3] & 0x3):
            raise ValueError(f"{msg_type}: bad length: {len(data) - end} trailing bytes after "
                             f"the {end - 4}-byte message")
        return message

    def cdr_length(self, msg_type: str, data: bytes) -> int:
        """Exact length [bytes] of the CDR message at the start of ``data``, encapsulation
        header and declared end padding included. ``data[:cdr_length(t, data)]`` drops what a
        serializer left after the message (Fast-CDR leaves bytes after an empty sequence),
        which strict readers reject.

        Raises:
            ValueError: bad encapsulation, or a message too short for its own lengths.
        """
        md = self.msgdef(msg_type)
        _check_encapsulation(data, msg_type)
        try:
            end, _ = md.getsize_cdr_to_ros1(memoryview(data)[4:], 0, None, 0, self.store)
        except Exception as err:  # struct.error, IndexError, rosbags' SerdeError
            raise ValueError(f"{msg_type}: malformed or truncated message: {err}") from err
        end += 4
        if end > len(data):
            raise ValueError(f"{msg_type}: truncated message: its lengths need {end} bytes, "
                             f"{len(data)} given")
        return min(len(data), end + (data[3] & 0x3))

    def _read(self, data: bytes, msg_type: str):
        md = self.msgdef(msg_type)
        _check_encapsulation(data, msg_type)
        try:
            message, end = md.deserialize_cdr_le(memoryview(data)[4:], 0, md.cls, self.store)
        except Exception as err:  # struct.error, UnicodeDecodeError, rosbags' SerdeError
            raise ValueError(f"{msg_type}: malformed or truncated message: {err}") from err
        if end + 4 > len(data):
            raise ValueError(f"{msg_type}: truncated message: its lengths need {end + 4} "
                             f"bytes, {len(data)} given")
        return message, end + 4


def _check_encapsulation(data, msg_type: str) -> None:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise TypeError(f"{msg_type}: expected bytes, got {type(data).__name__}")
    if len(data) < 4 or data[0] != 0 or data[1] != 1:
        raise ValueError(f"{msg_type}: bad encapsulation {bytes(data[:4]).hex(' ')}: expected "
                         "CDR little-endian (00 01 ..)")


@functools.lru_cache(maxsize=1)
def installed_types() -> InstalledTypes:
    """The shared :class:`InstalledTypes` of the installed definitions."""
    return InstalledTypes()
