"""A subscription that says which publisher sent each message (its GID).

rclpy (Jazzy, 7.1) hands a callback the message info as source/received timestamps and
sequence numbers only: rcl's ``rmw_message_info_t.publisher_gid`` is dropped on the way
to Python. hand_driver needs it to tell traj_cnn's trajectories from anyone else's
(``accept_from``), so this module takes the messages itself: an rcl subscription made
through rclpy's own bindings, in the executor's wait set as a :class:`Waitable`, and on
each wake one ``rcl_take_serialized_message`` through ctypes, which fills the message
info. The CDR bytes become the message with ``rclpy.serialization``.

The publisher GID is the same 16 bytes that ``Node.get_publishers_info_by_topic`` gives
as ``endpoint_gid`` (Fast DDS, Cyclone DDS: the writer's GUID), so a caller maps a
message to the node that published it by the graph. How the ctypes layout is checked:
see :meth:`_Rcl.take`.
"""

from __future__ import annotations

import ctypes
from collections.abc import Callable
from typing import Any

from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.serialization import deserialize_message
from rclpy.type_support import check_is_valid_msg_type
from rclpy.waitable import NumberOfEntities, Waitable

from hand_driver.errors import HandDriverError

GID_SIZE = 16  # RMW_GID_STORAGE_SIZE in Jazzy
RCL_RET_OK = 0
RCL_RET_SUBSCRIPTION_TAKE_FAILED = 401


class _Allocator(ctypes.Structure):  # rcutils_allocator_t
    _fields_ = [("allocate", ctypes.c_void_p), ("deallocate", ctypes.c_void_p),
                ("reallocate", ctypes.c_void_p), ("zero_allocate", ctypes.c_void_p),
                ("state", ctypes.c_void_p)]


class _SerializedMessage(ctypes.Structure):  # rcutils_uint8_array_t
    _fields_ = [("buffer", ctypes.POINTER(ctypes.c_uint8)),
                ("buffer_length", ctypes.c_size_t), ("buffer_capacity", ctypes.c_size_t),
                ("allocator", _Allocator)]


class _Gid(ctypes.Structure):  # rmw_gid_t
    _fields_ = [("implementation_identifier", ctypes.c_void_p),
                ("data", ctypes.c_uint8 * GID_SIZE)]


class _MessageInfo(ctypes.Structure):  # rmw_message_info_t
    _fields_ = [("source_timestamp", ctypes.c_int64), ("received_timestamp", ctypes.c_int64),
                ("publication_sequence_number", ctypes.c_uint64),
                ("reception_sequence_number", ctypes.c_uint64),
                ("publisher_gid", _Gid), ("from_intra_process", ctypes.c_bool)]


def _loaded_library(name: str) -> ctypes.CDLL:
    """The copy of ``name`` that rclpy already loaded (the same symbols and state)."""
    with open("/proc/self/maps") as maps:
        for line in maps:
            path = line.split()[-1]
            if path.endswith("/" + name):
                return ctypes.CDLL(path)
    raise HandDriverError(f"{name} is not loaded in this process (is rclpy imported?); "
                          "hand_driver needs it to see who published a trajectory")


class _Rcl:
    """The four C functions a take needs, typed once per process."""

    _instance: _Rcl | None = None

    def __init__(self) -> None:
        rcl = _loaded_library("librcl.so")
        rcutils = _loaded_library("librcutils.so")
        rcutils.rcutils_get_default_allocator.restype = _Allocator
        rcutils.rcutils_get_default_allocator.argtypes = []
        rcutils.rcutils_uint8_array_init.restype = ctypes.c_int
        rcutils.rcutils_uint8_array_init.argtypes = [
            ctypes.POINTER(_SerializedMessage), ctypes.c_size_t, ctypes.POINTER(_Allocator)]
        rcutils.rcutils_uint8_array_fini.restype = ctypes.c_int
        rcutils.rcutils_uint8_array_fini.argtypes = [ctypes.POINTER(_SerializedMessage)]
        rcl.rcl_take_serialized_message.restype = ctypes.c_int
        rcl.rcl_take_serialized_message.argtypes = [
            ctypes.c_void_p, ctypes.POINTER(_SerializedMessage), ctypes.POINTER(_MessageInfo),
            ctypes.c_void_p]
        rcl.rmw_get_implementation_identifier.restype = ctypes.c_void_p
        rcl.rmw_get_implementation_identifier.argtypes = []
        self.rcutils, self.rcl = rcutils, rcl
        self.implementation = rcl.rmw_get_implementation_identifier()

    @classmethod
    def get(cls) -> _Rcl:
        if cls._instance is None:
            cls._instance = cls()
        return cls._instance

    def take(self, subscription_pointer: int) -> tuple[bytes, bytes | None] | None:
        """One message as (CDR bytes, publisher GID or None), or None when none waits.

        The ctypes structures are Jazzy's (``RMW_GID_STORAGE_SIZE`` 16). As a check of
        that layout every take compares the GID's ``implementation_identifier`` pointer
        with ``rmw_get_implementation_identifier()``: on a mismatch the sender is reported
        unknown (``None``) instead of read from the wrong bytes.
        """
        allocator = self.rcutils.rcutils_get_default_allocator()
        message = _SerializedMessage()
        if self.rcutils.rcutils_uint8_array_init(ctypes.byref(message), 0,
                                                 ctypes.byref(allocator)) != RCL_RET_OK:
            raise HandDriverError("could not allocate a serialized message buffer")
        try:
            info = _MessageInfo()
            ret = self.rcl.rcl_take_serialized_message(
                ctypes.c_void_p(subscription_pointer), ctypes.byref(message),
                ctypes.byref(info), None)
            if ret == RCL_RET_SUBSCRIPTION_TAKE_FAILED:
                return None
            if ret != RCL_RET_OK:
                raise HandDriverError(f"rcl_take_serialized_message failed (rcl error {ret})")
            data = ctypes.string_at(message.buffer, message.buffer_length)
            gid = info.publisher_gid
            known = gid.implementation_identifier == self.implementation
            return data, bytes(gid.data) if known else None
        finally:
            self.rcutils.rcutils_uint8_array_fini(ctypes.byref(message))


class SenderSubscription(Waitable):
    """``callback(msg, publisher_gid)`` for every message on ``topic``.

    ``publisher_gid`` is 16 bytes (compare with ``bytes(info.endpoint_gid)`` of
    ``get_publishers_info_by_topic``), or None when the take could not tell. ``wrap``
    (e.g. node_common's ``guarded``) wraps the delivery, decoding included. The
    subscription is an ordinary one in the graph (``ros2 topic info`` lists it); it runs
    in the node's default callback group. Call :meth:`destroy` before the node's
    ``destroy_node``.
    """

    def __init__(self, node: Node, msg_type: Any, topic: str, qos: QoSProfile,
                 callback: Callable[[Any, bytes | None], None],
                 wrap: Callable[[Callable[..., Any]], Callable[..., Any]] | None = None) -> None:
        self._rcl = _Rcl.get()
        check_is_valid_msg_type(msg_type)  # imports the type support
        with node.handle:
            self._handle = _rclpy.Subscription(node.handle, msg_type, topic,
                                               qos.get_c_qos_profile())
        super().__init__(node.default_callback_group)
        self.node, self.msg_type, self.topic, self.callback = node, msg_type, topic, callback
        # A failed take or decode raises from _deliver, inside ``wrap`` (the node's guard
        # that logs and counts): nothing raised here may leave the executor's spin.
        self._deliver = wrap(self.deliver_message) if wrap is not None else self.deliver_message
        self._index: int | None = None
        self._ready = False
        node.add_waitable(self)
        # what rclpy's create_subscription adds: a warning for a publisher whose QoS
        # does not match (e.g. best effort), since no message of it will arrive
        self._event_handlers = SubscriptionEventCallbacks().create_event_handlers(
            node.default_callback_group, self._handle, topic)
        for handler in self._event_handlers:
            node.add_waitable(handler)

    def publisher_count(self) -> int:
        """Publishers matched with this subscription right now (DDS matching)."""
        with self._handle:
            return self._handle.get_publisher_count()

    # --- the Waitable API (called by the executor) ---------------------------------------
    def __enter__(self) -> None:
        self._handle.__enter__()

    def __exit__(self, t, v, tb) -> None:
        self._handle.__exit__(t, v, tb)

    def get_num_entities(self) -> NumberOfEntities:
        """One subscription in the wait set."""
        return NumberOfEntities(num_subs=1)

    def add_to_wait_set(self, wait_set) -> None:
        """Put the rcl subscription in the executor's wait set."""
        self._index = wait_set.add_subscription(self._handle)

    def is_ready(self, wait_set) -> bool:
        """Whether a message waits (the executor then calls take_data)."""
        if self._index is not None and wait_set.is_ready("subscription", self._index):
            self._ready = True
        return self._ready

    def take_data(self) -> tuple[bytes, bytes | None] | Exception | None:
        """Take one message with its sender; a failure is returned, raised in delivery."""
        if not self._ready:
            return None
        self._ready = False
        try:
            with self._handle:
                return self._rcl.take(self._handle.pointer)
        except Exception as err:  # noqa: BLE001 - raised again in _deliver, guarded
            return err

    async def execute(self, taken_data: tuple[bytes, bytes | None] | Exception | None
                      ) -> None:
        """Deliver what take_data took."""
        if taken_data is not None:
            self._deliver(taken_data)

    def deliver_message(self, taken: tuple[bytes, bytes | None] | Exception) -> None:
        """Decode the message and call the callback with it and its publisher's GID."""
        if isinstance(taken, Exception):
            raise taken
        data, gid = taken
        self.callback(deserialize_message(data, self.msg_type), gid)

    def destroy(self) -> None:
        """Leave the node's wait set and destroy the rcl subscription."""
        for waitable in (*self._event_handlers, self):
            if waitable in self.node.waitables:
                self.node.remove_waitable(waitable)
        for handler in self._event_handlers:
            handler.destroy()
        self._handle.destroy_when_not_in_use()
