"""Message definitions and RIHS01 type hashes of the message types a bag records.

For each type a bag needs two things: the schema, the *complete message definition* in
rosbag2's ``ros2msg`` encoding (the type's fields, then every type it uses, each once,
each after a line of 80 ``=`` and a line ``MSG: pkg/Type``), and the channel's
``topic_type_hash``, the RIHS01 hash that rclpy's publishers announce for the type.

Both come from rosbags' type system: ``Typestore.generate_msgdef`` writes the definition
and ``Typestore.hash_rihs01`` the hash. The type trees come from one of two sources:

1. rosbags' ROS 2 Jazzy typestore (``get_typestore(Stores.ROS2_JAZZY)``), for every type
   it holds whose hash is the one the publishers announce (when the caller knows it);
2. otherwise the installed interface files, ``<prefix>/share/<pkg>/msg/<Type>.msg``
   found through the ament index, parsed with rosbags' ``.msg`` parser into a store of
   their own (the type and everything it uses, all from the files). This covers types
   the typestore lacks (custom packages, types newer than the typestore) and types that
   changed since it was made.

One correction is applied when hashing: rosidl hashes a ``.msg`` field of type ``char``
as ``uint8`` (the IDL type the ``.msg`` ``char`` maps to), rosbags 0.11.9 as the IDL
``char``; for ``std_msgs/msg/Char`` and every type holding a ``char`` (``char[16]`` GIDs
of ``service_msgs`` and ``rmw_dds_common``) its hash differs from the one rclpy announces.
The hash is therefore computed on a copy of the type tree with ``char`` fields written as
``uint8``; the definition text keeps ``char``.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable, cast

from rosbags.interfaces import Nodetype
from rosbags.interfaces.typing import Constdefs, Fielddefs, FieldDesc, Typesdict
from rosbags.typesys import Stores, TypesysError, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from .errors import BagError, DefinitionNotFoundError

__all__ = [
    "FROM_INSTALLED_FILES",
    "FROM_TYPESTORE",
    "MessageDefinition",
    "find_definition",
    "parse_type_name",
    "type_name_of",
]

#: :attr:`MessageDefinition.source` of a definition from rosbags' Jazzy typestore.
FROM_TYPESTORE = "rosbags typestore (ROS 2 Jazzy)"
#: :attr:`MessageDefinition.source` of a definition from the installed ``.msg`` files.
FROM_INSTALLED_FILES = "installed .msg files"


@dataclass(frozen=True)
class MessageDefinition:
    """The schema and type hash of one message type.

    Attributes:
        type_name: ``pkg/msg/Type``.
        text: the complete ``ros2msg`` definition (the bag's schema data).
        type_hash: the RIHS01 hash of the type, ``RIHS01_`` and 64 hex digits.
        source: :data:`FROM_TYPESTORE` or :data:`FROM_INSTALLED_FILES`.
    """

    type_name: str
    text: str
    type_hash: str
    source: str


# --------------------------------------------------------------------------- type names


def parse_type_name(type_name: str) -> tuple[str, str, str]:
    """Split ``pkg/msg/Type`` or ``pkg/Type`` into ``(pkg, "msg", "Type")``.

    Raises:
        BagError: the name has another shape.
    """
    parts = type_name.split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or parts[1] not in ("msg", "srv", "action") or not all(
        p and (p[0].isalpha()) and p.replace("_", "").isalnum() for p in parts
    ):
        raise BagError(f"message type name must look like 'pkg/msg/Type' or 'pkg/Type', got {type_name!r}")
    return parts[0], parts[1], parts[2]


def type_name_of(msg_type: type | object) -> str:
    """The ROS type name ``pkg/msg/Type`` of a generated Python message class (or instance)."""
    cls = msg_type if isinstance(msg_type, type) else type(msg_type)
    module = getattr(cls, "__module__", "")
    parts = module.split(".")
    if len(parts) < 2 or parts[1] not in ("msg", "srv", "action"):
        raise BagError(f"{cls!r} is not a generated ROS message class (module {module!r})")
    return f"{parts[0]}/{parts[1]}/{cls.__name__}"


# --------------------------------------------------------------------------- lookup


def find_definition(type_name: str, type_hash: str | None = None) -> MessageDefinition:
    """The definition and hash of ``type_name`` (``pkg/msg/Type`` or ``pkg/Type``).

    Args:
        type_hash: the hash the topic's publishers announce, if known. The typestore's
            definition is used only when its hash is this one; else the installed files'.
            When neither matches, the installed files' definition is returned (the
            typestore's if no files are installed); its ``type_hash`` is its own.

    Raises:
        BagError: the type name is malformed.
        DefinitionNotFoundError: the typestore lacks the type (or its hash differs) and
            no installed ``.msg`` file defines it, or one of those files cannot be parsed.
    """
    package, kind, name = parse_type_name(type_name)
    return _find_definition(f"{package}/{kind}/{name}", type_hash)


@lru_cache(maxsize=256)
def _find_definition(type_name: str, type_hash: str | None) -> MessageDefinition:
    store = _jazzy_typestore()
    found = None
    if type_name in store.fielddefs:
        found = _definition(store, type_name, FROM_TYPESTORE)
        if type_hash is None or found.type_hash == type_hash:
            return found
    try:
        return _definition(_installed_typestore(type_name), type_name, FROM_INSTALLED_FILES)
    except DefinitionNotFoundError:
        if found is None:
            raise
        return found  # the typestore's, not matching the announced hash, is all there is


@lru_cache(maxsize=1)
def _jazzy_typestore() -> Typestore:
    return get_typestore(Stores.ROS2_JAZZY)


def _definition(store: Typestore, type_name: str, source: str) -> MessageDefinition:
    text, _ = store.generate_msgdef(type_name, ros_version=2)
    return MessageDefinition(type_name, text, _rihs01(store, type_name), source)


def _nested_type(desc: FieldDesc) -> str | None:
    """The message type a field holds (itself or as array/sequence elements), or None."""
    kind, arg = cast("tuple[Nodetype, Any]", desc)
    if kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
        kind, arg = arg[0]
    return str(arg) if kind == Nodetype.NAME else None


def _char_as_uint8(desc: FieldDesc) -> FieldDesc:
    """The field with a ``.msg`` ``char`` written as ``uint8``, as rosidl hashes it."""
    kind, arg = cast("tuple[Nodetype, Any]", desc)
    if kind == Nodetype.BASE and arg[0] == "char":
        return (Nodetype.BASE, ("uint8", arg[1]))
    if kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
        element, size = arg
        return cast(FieldDesc, (kind, (_char_as_uint8(element), size)))
    return desc


def _type_tree(type_name: str, definition_of: Callable[[str], tuple[Constdefs, Fielddefs]]) -> Typesdict:
    """``type_name`` and every type it uses (recursively), each with ``definition_of(name)``."""
    tree: Typesdict = {}
    pending = [type_name]
    while pending:
        name = pending.pop()
        if name not in tree:
            tree[name] = definition_of(name)
            pending.extend(n for _, desc in tree[name][1] if (n := _nested_type(desc)) is not None)
    return tree


def _rihs01(store: Typestore, type_name: str) -> str:
    """RIHS01 hash of ``type_name`` in ``store``, with ``char`` fields hashed as rosidl does."""
    hashing = Typestore()
    hashing.register({
        name: (consts, [(field, _char_as_uint8(desc)) for field, desc in fields])
        for name, (consts, fields) in _type_tree(type_name, store.fielddefs.__getitem__).items()
    })
    return hashing.hash_rihs01(type_name)


# --------------------------------------------------------------------------- installed files


def _share_directory(package: str) -> Path:
    """``share/<package>`` from the ament index; falls back to this interpreter's prefix."""
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

        try:
            return Path(get_package_share_directory(package))
        except (PackageNotFoundError, OSError):  # OSError: AMENT_PREFIX_PATH unset
            pass
    except ImportError:
        pass
    candidate = Path(sys.prefix) / "share" / package
    if (candidate / "package.xml").exists() or candidate.is_dir():
        return candidate
    raise DefinitionNotFoundError(
        f"package {package!r} is not in the ament index (AMENT_PREFIX_PATH="
        f"{os.environ.get('AMENT_PREFIX_PATH', '')!r}) nor under {sys.prefix}/share"
    )


def _interface_file(type_name: str) -> Path:
    """Path of the installed ``.msg`` file of ``type_name`` (``pkg/msg/Type``).

    Raises:
        DefinitionNotFoundError: the package or the file is not installed.
    """
    package, kind, name = type_name.split("/")
    path = _share_directory(package) / kind / f"{name}.msg"
    if not path.is_file():
        raise DefinitionNotFoundError(f"no .msg definition for {type_name!r}: {path} does not exist")
    return path


def _parse_installed(type_name: str) -> tuple[Constdefs, Fielddefs]:
    """Constants and fields of ``type_name`` from its installed ``.msg`` file."""
    path = _interface_file(type_name)
    try:
        return get_types_from_msg(path.read_text(encoding="utf-8"), type_name)[type_name]
    except TypesysError as exc:
        raise DefinitionNotFoundError(f"{path} (definition of {type_name!r}) cannot be parsed: {exc}") from None


def _installed_typestore(type_name: str) -> Typestore:
    """A typestore of ``type_name`` and every type it uses, all parsed from installed files."""
    store = Typestore()
    store.register(_type_tree(type_name, _parse_installed))
    return store
