"""ROS 2 nodes around :mod:`hrudder_core` (thin rclpy adapters; no logic here).

* :mod:`hrudder_ros.node` – the online redistributor node ``hrudder``;
* :mod:`hrudder_ros.keychest_sim` – the key-chest simulator node ``keychest_sim``;
* :mod:`hrudder_ros.demo` – the live demo (both as separate processes);
* :mod:`hrudder_ros.qos`, :mod:`hrudder_ros.packing`, :mod:`hrudder_ros.params` – shared helpers;
* :mod:`hrudder_ros.params_file` – the shipped parameter file of the ROS package (``ros/hrudder_ros``).
"""
