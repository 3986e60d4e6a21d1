"""ROS 2 bags in MCAP: the message definitions we write and a rosbag2 folder writer.

Knows nothing of torch, Lightning or Hydra.
"""

from fillsense.bags.msgdefs import MSGDEFS, msgdef
from fillsense.bags.writer import BagWriteError, BagWriter

__all__ = ["MSGDEFS", "BagWriteError", "BagWriter", "msgdef"]
