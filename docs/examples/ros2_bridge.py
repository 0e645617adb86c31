"""ROS 2 -> Omnisurface bridge (an example; NEEDS A ROS 2 INSTALL: rclpy, geometry_msgs,
std_msgs; it is not part of the test suite).

Subscribes to
  /omnisurface/arrow  geometry_msgs/PoseStamped  an arrow at the pose (frame "plane" or "robot"
                                                 in header.frame_id), pointing along its x axis
  /omnisurface/say    std_msgs/String            a line of text at the top of the area
and forwards them to the robot API with a 2 s time-to-live, re-sent while messages keep
coming, plus a heartbeat: if this node dies, its symbols go away within a second.

    source /opt/ros/jazzy/setup.bash
    python3 docs/examples/ros2_bridge.py --url http://127.0.0.1:8765
    ros2 topic pub -r 5 /omnisurface/arrow geometry_msgs/PoseStamped \
      "{header: {frame_id: plane}, pose: {position: {x: 0.15, y: 0.10}, orientation: {w: 1.0}}}"

Positions in ROS are metres; the API takes millimetres.
"""

import argparse
import math
import sys
from pathlib import Path

import rclpy
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from std_msgs.msg import String

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))    # or copy app/api/client.py next to this file
from app.api.client import ApiError, OmnisurfaceClient  # noqa: E402


class Bridge(Node):
    def __init__(self, url: str, token: str | None) -> None:
        super().__init__("omnisurface_bridge")
        self.omni = OmnisurfaceClient(url, token=token, client_id="ros2-bridge")
        self.omni.start_heartbeat(timeout_s=1.0)
        self.create_subscription(PoseStamped, "/omnisurface/arrow", self.on_arrow, 10)
        self.create_subscription(String, "/omnisurface/say", self.on_say, 10)

    def on_arrow(self, msg: PoseStamped) -> None:
        q = msg.pose.orientation
        yaw = math.degrees(math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z)))
        p = msg.pose.position
        frame = "robot" if msg.header.frame_id not in ("", "plane") else "plane"
        pos = [p.x * 1000, p.y * 1000] + ([p.z * 1000] if frame == "robot" else [])
        self.send("arrow", kind="arrow", position_mm=pos, rotation_deg=yaw, size_mm=100, color="#00ff40",
                  frame=frame, ttl_s=2.0)

    def on_say(self, msg: String) -> None:
        W, H = self.omni.status()["correction_area_mm"]
        self.send("say", kind="text", text=msg.data[:200], position_mm=[W / 2, H - 20], size_mm=15, ttl_s=5.0)

    def send(self, symbol_id: str, **symbol) -> None:
        try:
            self.omni.put_symbol(symbol_id, **symbol)
        except (ApiError, OSError) as exc:
            self.get_logger().warning(f"omnisurface: {exc}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--url", default="http://127.0.0.1:8765")
    ap.add_argument("--token", default=None)
    args = ap.parse_args()
    rclpy.init()
    node = Bridge(args.url, args.token)
    try:
        rclpy.spin(node)
    finally:
        node.omni.stop_heartbeat(disable=False)     # let the service clear our symbols
        node.destroy_node()
        rclpy.shutdown()


if __name__ == "__main__":
    main()
