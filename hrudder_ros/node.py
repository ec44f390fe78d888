"""The online redistribution node ``hrudder``: a thin rclpy adapter around
:class:`hrudder_core.online.OnlineRedistributor`.

    python -m hrudder_ros.node --ros-args -p action_slice:=[3,5] -p n_actions:=2 -p state_file:=hrudder.safetensors

Subscribes ``state_action`` (``[episode_id, step, f_1 … f_K]``) and
``episode_return`` (``[episode_id, G, length]``); for every valid step
publishes, in arrival order, ``redistributed_reward`` (``Float32`` r_t) and
``redistributed_reward/indexed`` (``[episode_id, step, r_t, ĝ_t, ĝ_t(ā_t)]``);
when an episode completes, one more indexed message
``[episode_id, length, residual, ĝ_{T−1}, ĝ_{−1}]`` with
``residual = G − Σ_t r_t``; and ``/diagnostics`` once per
``diagnostics_period_s``.  Bad input is logged with its reason, counted
(``dropped.<reason>`` in diagnostics) and dropped.  QoS and packings:
:mod:`hrudder_ros.qos`, :mod:`hrudder_ros.packing`.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from collections import Counter, deque
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.parameter_service import ParameterService
from std_msgs.msg import Float32, Float64MultiArray

from hrudder_core import topics
from hrudder_core.files import claim_target, prepare_target
from hrudder_core.online import EpisodeEnd, InvalidInput, OnlineConfig, OnlineRedistributor, checkpoint
from hrudder_core.online.config import Parameter, online_parameters
from hrudder_ros import packing, qos
from hrudder_ros.params import Param, declare_all
from hrudder_ros.spin import run_node, take_queued

#: Queued steps handled in one callback at most, so timers and returns still get their turn.
DRAIN_MAX = 64
#: Step latencies kept for the p50/p99 of diagnostics.
LATENCY_WINDOW = 10_000
#: At most this many log lines per second for one reason of bad input (all are counted).
LOG_PER_REASON_PER_S = 5
#: On shutdown, wait this long for a running retrain before leaving without it.
SHUTDOWN_TRAINING_WAIT_S = 5.0

#: The node's own parameters (the online ones come from :func:`online_parameters`).
NODE_PARAMS = [
    Param("checkpoint", "", "model (and optional memory) trained offline by python -m hrudder_core.train; '' = none"),
    Param("state_file", "", "memory and model saved here atomically and restored on start; '' = no state"),
    Param("save_every", 10, "also save the state file every this many finished episodes; 0 = at shutdown only", 0, 1_000_000),
    Param("torch_threads", 1, "torch intra-op threads (1 keeps per-step latency low; retraining runs beside it)", 1, 256),
    Param("diagnostics_period_s", 1.0, "period of /diagnostics", 0.01, 3600.0),
    Param("state_action_topic", topics.STATE_ACTION.name, f"input: {topics.STATE_ACTION.packing}"),
    Param("episode_return_topic", topics.EPISODE_RETURN.name, f"input: {topics.EPISODE_RETURN.packing}"),
    Param("reward_topic", topics.REWARD.name, "output: Float32 r_t, one per step"),
    Param("indexed_topic", topics.INDEXED.name, f"output: {topics.INDEXED.packing}"),
    Param("diagnostics_topic", topics.DIAGNOSTICS.name, "output: diagnostic_msgs/DiagnosticArray"),
    Param("state_action_batch_topic", topics.STATE_ACTION_BATCH.name, f"input: rows {topics.STATE_ACTION_BATCH.packing}"),
    Param("reward_batch_topic", topics.REWARD_BATCH.name, f"output: rows {topics.REWARD_BATCH.packing}"),
    Param("hardware_id", "", "hardware_id of the /diagnostics status (e.g. the robot); '' = the node's fully qualified name"),
    Param("parameter_services", True, "offer the parameter services (ros2 param list/get/dump); false saves their "
          "place in the executor's wait set (cost: README, parameter services)"),
]
#: A live node learns as it runs: it retrains every 25 episodes unless told otherwise
#: (the library and the offline tools default to a frozen model).
NODE_DEFAULTS = {"retrain_every": 25}
#: ROS cannot declare an empty integer array: ``[-1, -1]`` stands for "unknown".
UNKNOWN_SLICE = [-1, -1]


def online_params() -> list[Parameter]:
    """The online parameters as ROS parameters, generated from their one declaration."""
    rows = [replace(p, default=NODE_DEFAULTS.get(p.name, p.default)) for p in online_parameters()]
    return [replace(p, default=UNKNOWN_SLICE, description=p.description + " ([-1, -1] = unset)")
            if p.name == "action_slice" else p for p in rows]


PARAMS = online_params() + NODE_PARAMS


def online_config(p: dict) -> OnlineConfig:
    """The core configuration from the node's parameters (raises ``ValueError`` with the reason)."""
    values = {q.name: p[q.name] for q in online_parameters()}
    if list(values["action_slice"]) == UNKNOWN_SLICE:
        values["action_slice"] = ()
    return OnlineConfig.from_mapping(values)


def load_redistributor(config: OnlineConfig, state_file: str, checkpoint_file: str) -> tuple[OnlineRedistributor, str]:
    """The state file if it exists, else the checkpoint, else a fresh model; and where it came from.
    A damaged file raises ``ValueError``: one line naming the file and what is wrong."""
    for source in (state_file, checkpoint_file):
        if source and (Path(source).exists() or Path(source).is_symlink()):
            ckpt = checkpoint.load(source)  # its errors name the file
            try:
                return OnlineRedistributor(config, ckpt), source
            except ValueError as err:
                raise ValueError(f"{source}: {err}") from None
    if checkpoint_file:
        raise ValueError(f"checkpoint={checkpoint_file!r} does not exist")
    return OnlineRedistributor(config), "fresh"


def prepare_state_file(state_file: str):
    """At start, not at the first save: the state file is claimed for this process (two nodes
    on one state file would overwrite each other's state and remove each other's temporaries);
    its folder must take files; the temporaries of a save that was killed are removed.
    The claim (keep it open) and the removed temporaries."""
    try:
        claim = claim_target(state_file)
    except BlockingIOError:
        raise ValueError(f"state_file={state_file!r} is in use by another process") from None
    except OSError as err:
        raise ValueError(f"state_file={state_file!r}: its folder cannot be written ({err})") from None
    try:
        return claim, prepare_target(state_file)
    except OSError as err:
        claim.close()
        raise ValueError(f"state_file={state_file!r}: its folder cannot be written ({err})") from None


def unknown_parameters(node: Node) -> list[str]:
    """Parameters given on the command line or in a params file that ``node`` never declared."""
    # rclpy keeps the overrides of undeclared names silently; it has no public accessor for them.
    return sorted(set(node._parameter_overrides) - set(node._parameters))


def _join_started(thread: threading.Thread, timeout: float = 5.0) -> None:
    """Join ``thread``, also one that Ctrl-C caught inside its ``start()`` (not yet running:
    ``join`` refuses it until it runs, which it will)."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            thread.join()
            return
        except RuntimeError:  # "cannot join thread before it is started"
            if time.monotonic() > deadline:
                return
            time.sleep(0.01)


def percentile_ms(samples, q: float) -> float:
    return float(np.percentile(np.asarray(samples), q) * 1e3) if samples else float("nan")


class HrudderNode(Node):
    """See the module docstring."""

    def __init__(self, **kwargs):
        # The parameter services start after the parameters are read, so that
        # one of them (parameter_services) can turn them off.
        super().__init__("hrudder", **{"start_parameter_services": False, **kwargs})
        try:
            p = declare_all(self, PARAMS)
            unknown = unknown_parameters(self)
            if unknown:
                known = ", ".join(sorted(self._parameters))
                raise ValueError(f"unknown parameter(s) {', '.join(unknown)}; known: {known}")
            if p["parameter_services"]:
                self._parameter_service = ParameterService(self)
            config = online_config(p)
            self._state_claim, stray = prepare_state_file(p["state_file"]) if p["state_file"] else (None, [])
            self.core, source = load_redistributor(config, p["state_file"], p["checkpoint"])
        except ValueError:
            self.destroy_node()  # a half-built node would keep the process from exiting (and frees the claim)
            raise
        self.params = p
        torch.set_num_threads(p["torch_threads"])
        self.counts: Counter[str] = Counter()
        self.latencies: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self._log_times: dict[str, deque[float]] = {}
        self._save_thread: threading.Thread | None = None
        self._save_lock = threading.Lock()
        self._snapshots = self._written = 0  # snapshots taken, the latest written
        self._episodes_since_save = 0
        self.reward_pub = self.create_publisher(Float32, p["reward_topic"], qos.of(topics.REWARD))
        self.indexed_pub = self.create_publisher(Float64MultiArray, p["indexed_topic"], qos.of(topics.INDEXED))
        self.diag_pub = self.create_publisher(DiagnosticArray, p["diagnostics_topic"], qos.of(topics.DIAGNOSTICS))
        self.state_action_sub = self.create_subscription(
            Float64MultiArray, p["state_action_topic"], self.on_state_action, qos.of(topics.STATE_ACTION),
            event_callbacks=SubscriptionEventCallbacks(use_default_callbacks=False),
        )
        self.batch_pub = self.create_publisher(Float64MultiArray, p["reward_batch_topic"], qos.of(topics.REWARD_BATCH))
        self.create_subscription(
            Float64MultiArray, p["state_action_batch_topic"], self.on_batch, qos.of(topics.STATE_ACTION_BATCH)
        )
        self.episode_return_sub = self.create_subscription(
            Float64MultiArray, p["episode_return_topic"], self.on_episode_return, qos.of(topics.EPISODE_RETURN)
        )
        self.create_timer(p["diagnostics_period_s"], self.publish_diagnostics)
        self.create_timer(min(1.0, config.episode_timeout_s / 2), self.expire_episodes)
        stats = self.core.stats()
        if stray:
            self.get_logger().warning(f"removed {len(stray)} temporary file(s) of an interrupted save: {stray[0]}")
        self.get_logger().info(
            f"ready: {config.parsed_method}, state from {source}, {stats['episodes_stored']} episodes "
            f"({stats['patterns_stored']} patterns) in memory, model version {stats['model_version']}"
        )
        if self.core.restore_skipped:
            self.get_logger().warning(
                f"{self.core.restore_skipped} older episodes of {source} did not fit capacity={config.capacity}"
            )

    # ------------------------------------------------------------------ callbacks

    def _reject(self, err: InvalidInput) -> None:
        self.counts[f"dropped.{err.reason}"] += 1
        now = time.monotonic()
        recent = self._log_times.setdefault(err.reason, deque(maxlen=LOG_PER_REASON_PER_S))
        if len(recent) < LOG_PER_REASON_PER_S or now - recent[0] > 1.0:
            recent.append(now)
            self.get_logger().warning(f"dropped ({err.reason}): {err}")

    def on_state_action(self, msg: Float64MultiArray) -> None:
        """One step, then what queued behind it on both inputs (see :meth:`_drain`)."""
        self._step(msg)
        self._drain()

    def _drain(self) -> None:
        """Take the messages already queued (see :func:`take_queued`), a return and a step in
        turn, up to ``DRAIN_MAX`` of each: under backlog neither input starves the other (the
        step callback used to drain 64 steps per return, and episodes timed out waiting)."""
        for _ in range(DRAIN_MAX):
            ret = take_queued(self.episode_return_sub)
            if ret is not None:
                self._end(ret)
            step = take_queued(self.state_action_sub)
            if step is not None:
                self._step(step)
            if ret is None and step is None:
                return

    def _step(self, msg: Float64MultiArray) -> None:
        start = time.perf_counter()
        try:
            eid, step, features = packing.unpack_state_action(msg)
            reward, g, g_alt = self.core.step(eid, step, features, now=time.monotonic())
        except InvalidInput as err:
            self._reject(err)
            return
        self.reward_pub.publish(Float32(data=reward))
        self.indexed_pub.publish(packing.indexed(int(eid), int(step), reward, g, g_alt))
        self.latencies.append(time.perf_counter() - start)
        self.counts["steps"] += 1
        self._publish_completed()

    def on_batch(self, msg: Float64MultiArray) -> None:
        """Rows of many episodes; one reply with a row per input row, in order (NaN where dropped)."""
        start = time.perf_counter()
        try:
            rows = packing.unpack_state_action_batch(msg)
        except InvalidInput as err:
            self._reject(err)
            return
        results = self.core.step_batch(rows[:, 0], rows[:, 1], rows[:, 2:], now=time.monotonic())
        out = np.full((rows.shape[0], 5), np.nan)
        out[:, :2] = rows[:, :2]
        good = [i for i, r in enumerate(results) if not isinstance(r, InvalidInput)]
        if good:
            out[good, 2:] = [results[i] for i in good]  # one assignment, not one per row
        for err in results:
            if isinstance(err, InvalidInput):
                self._reject(err)
        self.batch_pub.publish(packing.reward_batch(out))
        accepted = len(good)
        if accepted:
            self.latencies.append((time.perf_counter() - start) / accepted)  # per step, as the single path
        self.counts["steps"] += accepted
        self.counts["batches"] += 1
        self._publish_completed()

    def on_episode_return(self, msg: Float64MultiArray) -> None:
        """One return, then what queued behind it on both inputs."""
        self._end(msg)
        self._drain()

    def _end(self, msg: Float64MultiArray) -> None:
        try:
            eid, ret, length = packing.unpack_episode_return(msg)
            self.core.end_episode(eid, ret, length, now=time.monotonic())
        except InvalidInput as err:
            self._reject(err)
        self._publish_completed()

    def _publish_completed(self) -> None:
        for end in self.core.pop_completed():
            self._publish_end(end)

    def _publish_end(self, end: EpisodeEnd) -> None:
        self.indexed_pub.publish(packing.indexed(end.episode_id, end.length, end.residual, end.g_last, end.g_first))
        self.counts["episodes"] += 1
        self._episodes_since_save += 1
        self._maybe_save()

    def _maybe_save(self) -> None:
        """Save in the background once ``save_every`` episodes ended since the last save began
        (the timer asks too: an episode that ended during a save is in the next one)."""
        every = self.params["save_every"]
        if self.params["state_file"] and every and self._episodes_since_save >= every:
            self._save_in_background()

    def expire_episodes(self) -> None:
        for err in self.core.expire(time.monotonic()):
            self._reject(err)
        self.core.poll()  # a retrain may have finished while no message arrived
        self._maybe_save()

    # ------------------------------------------------------------------ state

    def _save_in_background(self) -> None:
        if self._save_thread is not None and self._save_thread.is_alive():
            return  # the next episode end tries again
        self._episodes_since_save = 0
        ckpt = self.core.checkpoint()  # a snapshot: lists of immutable episodes, the current model's tensors
        self._snapshots += 1
        thread = threading.Thread(target=self._write, args=(ckpt, self._snapshots), name="hrudder-save", daemon=True)
        thread.start()
        self._save_thread = thread  # only once started: save_state may join it at any moment

    def _write(self, ckpt, number: int) -> None:
        """Write snapshot ``number`` unless a later one is written already (a background save
        interrupted by Ctrl-C may still run beside the final one); a failure (disk full, folder
        gone) is logged and counted, and the node goes on."""
        try:
            with self._save_lock:
                if number <= self._written:
                    return
                checkpoint.save(self.params["state_file"], ckpt)
                self._written = number
        except (OSError, ValueError, RuntimeError) as err:
            self.counts["save_failed"] += 1
            self.get_logger().error(f"saving {self.params['state_file']} failed: {' '.join(str(err).split())}")
            return
        self.counts["saves"] += 1

    def destroy_node(self) -> None:
        super().destroy_node()
        claim = getattr(self, "_state_claim", None)
        if claim is not None:  # the state file is free for the next node (a restart in this process)
            claim.close()

    def save_state(self) -> None:
        """Synchronous save (shutdown)."""
        if not self.params["state_file"] or self.core.model is None:
            return
        # Every save thread, not only the last one recorded: Ctrl-C (KeyboardInterrupt) may have hit
        # between starting one and recording it, and one left running inside the writer at exit aborts.
        for thread in threading.enumerate():
            if thread.name == "hrudder-save" and thread is not threading.current_thread():
                _join_started(thread)
        self._snapshots += 1
        self._write(self.core.checkpoint(), self._snapshots)

    # ------------------------------------------------------------------ diagnostics

    def diagnostics(self) -> dict[str, str]:
        values = {k: str(v) for k, v in self.core.stats().items()}
        values.update({k: str(v) for k, v in sorted(self.counts.items())})
        values.update({f"dropped.{k}": str(v) for k, v in self.core.dropped.items() if f"dropped.{k}" not in self.counts})
        lat = list(self.latencies)
        values["step_latency_p50_ms"] = f"{percentile_ms(lat, 50):.3f}"
        values["step_latency_p99_ms"] = f"{percentile_ms(lat, 99):.3f}"
        return values

    def publish_diagnostics(self) -> None:
        values = self.diagnostics()
        cold = self.core.cold_reason
        status = DiagnosticStatus(
            level=DiagnosticStatus.WARN if cold else DiagnosticStatus.OK,
            name=topics.redistributor_status(self.get_fully_qualified_name()),
            hardware_id=self.params["hardware_id"] or self.get_fully_qualified_name(),
            message=f"cold start, rewards are 0: {cold}" if cold else "redistributing",
            values=[KeyValue(key=k, value=v) for k, v in values.items()],
        )
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self.diag_pub.publish(msg)


def main(args=None) -> int:
    code, node = run_node(HrudderNode, "hrudder", args, before_destroy=HrudderNode.save_state)
    if node is not None:
        # A retrain thread still alive, running or just handed over, would abort the
        # interpreter's exit inside torch (Retrainer.join); the state is saved, so end its
        # training process, wait a little for the thread, and leave without finalising if it lingers.
        if node.core.training:
            node.core.retrainer.stop()
        if not node.core.wait_for_training(SHUTDOWN_TRAINING_WAIT_S):
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(code)
    return code


if __name__ == "__main__":
    sys.exit(main())
