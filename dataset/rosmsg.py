"""ROS serialisation shared by the bag reader and writer: the bag formats and their typestores.

ROS1 bags use the noetic typestore (plus ``tf2_msgs/msg/TFMessage``, which it lacks); rosbag2
bags (sqlite3 or mcap storage) use the humble typestore.
"""

from __future__ import annotations

import functools
from typing import Any, Literal, get_args

BagFormat = Literal["ros1", "ros2", "mcap"]
BAG_FORMATS: tuple[BagFormat, ...] = get_args(BagFormat)
TFMESSAGE_MSG = "geometry_msgs/TransformStamped[] transforms"


@functools.cache
def ros_typestore(fmt: BagFormat) -> Any:
    """The typestore a bag of format ``fmt`` is written (and, lacking definitions, read) with."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    if fmt == "ros1":
        store = get_typestore(Stores.ROS1_NOETIC)
        store.register(get_types_from_msg(TFMESSAGE_MSG, "tf2_msgs/msg/TFMessage"))
        return store
    return get_typestore(Stores.ROS2_HUMBLE)
