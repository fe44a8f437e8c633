"""The robot side of zenloc: what a robot's own program uses. Needs only proto/ and zenoh.

    from client import RobotClient, ZenohSettings
    from proto.models import LaserScan2D, Odometry2D

    with RobotClient.connect(ZenohSettings(connect=["tcp/10.0.0.5:7447"]), "r1") as robot:
        robot.send_odometry(Odometry2D(stamp=t, x=x, y=y, theta=th))
        robot.send_scan(LaserScan2D(...))
        print(robot.pose())                     # PoseEstimate2D: x, y, theta, covariance

* ``client.robot``   - RobotClient (send odometry and scans, get the pose, read acks and
  errors), query helpers
* ``client.session`` - ZenohSettings (endpoints, login, TLS) and open_session
* ``client.access``  - accounts and per-robot access rules (for a router or a service)
* ``client.replay``  - replay a recorded message stream with ack flow control

See docs/robot-api.md for a complete example.
"""

from client.robot import RobotClient, error_from_reply, query_one, query_trajectory, wait_for_service
from client.session import TlsSettings, ZenohSettings, loopback_pair, open_session

__all__ = ["RobotClient", "ZenohSettings", "TlsSettings", "open_session", "loopback_pair", "query_one",
           "query_trajectory", "wait_for_service", "error_from_reply"]
