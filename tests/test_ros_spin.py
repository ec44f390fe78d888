"""``run_node``, the ``main()`` of every node: a shutdown that arrives while a
callback is still publishing ends the node as cleanly as any other shutdown
(exit code 0, ``before_destroy`` run), on a real rclpy context and DDS."""

import pytest

rclpy = pytest.importorskip("rclpy")

from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy  # noqa: E402
from rclpy.node import Node  # noqa: E402
from std_msgs.msg import Float32  # noqa: E402

from hrudder_ros.spin import run_node  # noqa: E402


class Racer(Node):
    """Shuts the context down inside its own callback, as the signal handler does
    when Ctrl-C lands mid-callback, and publishes afterwards."""

    def __init__(self):
        super().__init__("racer")
        self.pub = self.create_publisher(Float32, "race", 1)
        self.create_timer(0.01, self.tick)
        self.saved = False

    def tick(self):
        rclpy.shutdown()
        self.pub.publish(Float32(data=1.0))


def test_publish_racing_shutdown_ends_cleanly(ros_domain):
    code, node = run_node(Racer, "racer", args=[], before_destroy=lambda n: setattr(n, "saved", True))
    assert code == 0
    assert node.saved


def test_publish_failing_on_a_live_context_still_raises(ros_domain):
    class Broken(Racer):
        def tick(self):
            raise _rclpy.RCLError("not a shutdown")

    with pytest.raises(_rclpy.RCLError, match="not a shutdown"):
        run_node(Broken, "broken", args=[])
    assert not rclpy.ok()  # the context was still shut down on the way out
