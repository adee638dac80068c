# Copyright 2026 imu_bridge developers
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""
The ROS side of the gyro bias: ``~/calibrate``, ``~/gyro_bias``, the file and the diagnostics.

The node creates one :class:`GyroBiasManager` at configure, for its stream, and destroys it at
cleanup and shutdown. The estimation is pure (:mod:`imu_bridge.gyro_bias`), the subtraction and
the feeding per sample are the stream's (:class:`~imu_bridge.imu_stream.ImuStream`); this module
decides when, and tells the world.

Threads. Everything here runs on the executor thread except :meth:`CalibrationWindow.add`, which
the reader thread calls for every sample while a calibration collects. ``~/calibrate`` is an
``async`` callback: rclpy runs it as a task, which awaits an rclpy ``Future`` that the node's timer
completes once the window is over, so the executor goes on serving other services, parameters and
diagnostics for the whole window (rclpy/executors.py: a pending task is resumed at the start of
each wait, between the callbacks that become ready). The service has a reentrant callback group
of its own: a task holds its group until it ends, and in the node's default (mutually exclusive)
group it would hold back the timer that ends it, and every other callback, for the whole window.
"""

import os
import threading
import time
from typing import Callable, Dict, Optional, Tuple

from geometry_msgs.msg import Vector3Stamped
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from std_srvs.srv import Trigger

from .calibration_file import axes_refusal, CalibrationFileError, canonical_axes
from .calibration_file import read_calibration, StoredCalibration, write_calibration
from .gyro_bias import BiasTracker, Calibration, CalibrationResult, Retries, STANDARD_GRAVITY

Vector = Tuple[float, float, float]
POLL_PERIOD_S = 0.1             # how soon a finished window is answered
TRACK_PUBLISH_PERIOD_S = 1.0    # ~/gyro_bias at most this often while tracking
# The longest the verdict waits after the window's end for a batch of its last samples, in window
# lengths: a 2 s batch sent 1.5 s late into a 3 s window is 3.5 s old at its oldest.
LAG_WINDOWS = 2.0
BIAS_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


class CalibrationWindow:
    """
    A :class:`Calibration` shared by the reader thread (``add``) and the executor (``finish``).

    The lock is taken only while a calibration runs (the stream feeds nothing otherwise), and
    makes the hand-over exact: once :meth:`finish` has judged the window, no sample changes it.

    The window runs on ``clock`` (monotonic). A sample is placed on it by its age when its
    message came: ``clock()`` then, less the receive time minus its stamp (both on the host's
    clock, read within one message), not by its stamp alone: a stamp follows the host's wall
    clock, which may step by an hour (NTP, a user), and then no stamp fell in the window, or
    every one after it. (A forward step in device-time mode still ages the samples by the step
    until the clock mapping resyncs, about device_time.max_jump_s: they may fall before the
    window, which is then judged on fewer.) So the samples of a batch keep their spacing (the
    tilt check's parts need it), and a sample taken before the window opened (a kept MQTT
    session's backlog at activate) falls before it and is not counted. A sample stamped at its
    receive time (no device time) cannot be told from a fresh one, and a batch of such samples
    is one instant.
    """

    def __init__(self, calibration: Calibration,
                 clock: Callable[[], float] = time.monotonic) -> None:
        """
        Share ``calibration``, whose window is on ``clock``.

        :param calibration: a window started at a ``clock()`` time.
        :param clock: seconds, monotonic; the times of the samples and of :meth:`finish`.
        """
        self._calibration = calibration
        self._clock = clock
        self._lock = threading.Lock()
        self._closed = False
        self._lag = 0.0             # the oldest a counted sample was when it came, at most
        #                             LAG_WINDOWS window lengths (a batch's span and its delay)

    def add(self, gyro: Vector, accel: Vector, t_s: float, receive_s: float) -> None:
        """Count one sample stamped ``t_s`` of a message received at ``receive_s`` (reader)."""
        age = receive_s - t_s
        with self._lock:
            if not self._closed and self._calibration.add(gyro, accel, self._clock() - age) \
                    and age > self._lag:
                self._lag = min(age, LAG_WINDOWS * self._calibration.duration_s)

    def finish(self, now_s: float) -> Optional[CalibrationResult]:
        """
        Return the verdict once the window is over at ``now_s``, else None (executor).

        Over means its end has passed by as long as the oldest counted sample was when it came
        (the batch holding the window's last samples arrives that long after them), but by no
        more than :data:`LAG_WINDOWS` window lengths (a backlog draining slowly grows it).
        """
        with self._lock:
            if self._closed or not self._calibration.done(now_s - self._lag):
                return None
            self._closed = True
            return self._calibration.result()

    def close(self) -> None:
        """Count no more samples."""
        with self._lock:
            self._closed = True


class GyroBiasManager:
    """Calibrate on request or at activate, persist, track, publish and report the gyro bias."""

    def __init__(self, node, stream) -> None:
        """
        Read the ``calibration.*`` parameters and the file, and create the ROS entities.

        :param node: the bridge node (parameters, logger, entities).
        :param stream: the :class:`~imu_bridge.imu_stream.ImuStream` whose bias this is.
        """
        self._node = node
        self._stream = stream
        self._log = node.get_logger()
        p = node.get_parameter
        self._duration = p('calibration.duration_s').value
        self._max_stddev = p('calibration.max_gyro_stddev').value
        self._tolerance = p('calibration.accel_tolerance').value
        # Expanded once, here, as device_time.state_file is: '~/gyro.yaml' is the user's home.
        self._path = os.path.expanduser(p('calibration.file').value)
        if self._path:
            self._log.info(f'calibration file: {self._path}')
        self._on_activate = p('calibration.on_activate').value
        self._frame_id = p('frame_id').value
        self._axes = canonical_axes(p('axes').value)     # checked by the stream's configure
        self._active = False
        self._auto = False                       # the running window is on_activate's
        self._auto_wanted = False                # on_activate's calibration has not succeeded
        self._retries = Retries()                # on_activate's, after refusals
        self._window: Optional[CalibrationWindow] = None
        self._reading = None                     # activate's SubscriberWait, if it may wait
        self._request: Optional[Future] = None   # a ~/calibrate caller waits on it
        self._setting = False                    # our own set_parameters, not the user's
        bias = tuple(p('gyro_bias').value)
        self.source = 'from parameter' if any(bias) else 'no'
        self.calibrated_at: Optional[float] = None
        stored = self._read_file()
        gravity = STANDARD_GRAVITY          # until a calibration measures this accelerometer's
        if stored is not None:
            bias, self.source, self.calibrated_at = stored.gyro_bias, 'from file', \
                stored.calibrated_at
            gravity = stored.gravity or gravity
            self._set_parameter(bias)
        tracker = None
        if p('calibration.track_when_still').value:
            tracker = BiasTracker(bias, p('calibration.track_alpha').value, gravity=gravity)
        stream.tracker = tracker
        stream.set_gyro_bias(bias)
        self._tracker = tracker
        self._published_version = tracker.version if tracker else 0
        self._published_at = 0.0
        self._pub = node.create_publisher(Vector3Stamped, '~/gyro_bias', BIAS_QOS)
        self._service = node.create_service(Trigger, '~/calibrate', self._on_calibrate,
                                            callback_group=ReentrantCallbackGroup())
        # The poll runs only while something needs it (a window open, a tracker publishing):
        # idle, it woke the executor ten times a second for nothing.
        self._timer = node.create_timer(POLL_PERIOD_S, self._tick)
        self._idle_timer()
        self._publish()

    def _idle_timer(self) -> None:
        if self._window is None and self._tracker is None and self._retries.due_s is None:
            self._timer.cancel()

    # -- the bias ---------------------------------------------------------------------------
    @property
    def bias(self) -> Vector:
        """Return the bias in use, rad/s."""
        return self._stream.gyro_bias

    def _read_file(self) -> Optional[StoredCalibration]:
        if not self._path:
            return None
        try:
            stored = read_calibration(self._path, self._tolerance)   # the calibration's rule
        except CalibrationFileError as exc:
            self._log.warning(f'{exc}; going on with gyro_bias')
            return None
        if stored is not None and stored.frame_id and stored.frame_id != self._frame_id:
            self._log.warning(f'calibration file {self._path} is for frame {stored.frame_id}, '
                              f'this node publishes {self._frame_id}; using it anyway')
        # The bias is in published axes: under another mapping it lands on the wrong axes.
        reason = axes_refusal(stored.axes, self._axes) if stored is not None else ''
        if reason:
            self._log.warning(f'calibration file {self._path} {reason}: not applied, going on '
                              'with gyro_bias (calibrate again)')
            return None
        return stored

    def _set_parameter(self, bias: Vector) -> None:
        self._setting = True
        try:
            self._node.set_parameters([Parameter('gyro_bias', Parameter.Type.DOUBLE_ARRAY,
                                                 [float(b) for b in bias])])
        finally:
            self._setting = False

    def on_parameter(self, bias) -> None:
        """Apply a ``gyro_bias`` the user set (executor thread, already validated)."""
        if self._setting:
            return
        self._stream.set_gyro_bias(tuple(bias))
        self.source = 'from parameter' if any(bias) else 'no'
        self.calibrated_at = None
        self._publish()

    def _publish(self) -> None:
        msg = Vector3Stamped()
        msg.header.stamp = self._node.get_clock().now().to_msg()
        msg.header.frame_id = self._frame_id
        msg.vector.x, msg.vector.y, msg.vector.z = self.bias
        self._pub.publish(msg)
        self._published_at = time.monotonic()
        if self._tracker is not None:
            self._published_version = self._tracker.version

    # -- calibration ------------------------------------------------------------------------
    async def _on_calibrate(self, request: Trigger.Request,
                            response: Trigger.Response) -> Trigger.Response:
        done = Future()
        reason = self._start(done)
        if reason:
            response.success, response.message = False, f'refused: {reason}'
            return response
        response.success, response.message = await done
        return response

    def _start(self, request: Optional[Future] = None) -> str:
        """Start a window; return why not, or ''."""
        if not self._active:
            return 'not active: a calibration needs samples (activate the node first)'
        if self._window is not None:
            if request is None or not self._auto:
                return 'a calibration is already running'
            # An operator's request takes over on_activate's window: the board is still now.
            self._end_window()
            self._log.info('~/calibrate takes over the automatic calibration')
        window = CalibrationWindow(Calibration(self._duration, self._max_stddev,
                                               self._tolerance, start_s=time.monotonic()))
        self._window, self._request, self._auto = window, request, request is None
        self._retries.due_s = None          # a window runs: no automatic one is planned
        self._stream.calibration = window
        self._timer.reset()
        text = f'calibrating the gyro bias: keep the board still for {self._duration:g} s'
        if request is None and self._retries.refused > 0:
            self._log.debug(text)           # an automatic retry: its refusal was told once
        else:
            self._log.info(text)
        return ''

    def _tick(self) -> None:
        window = self._window
        if window is not None:
            result = window.finish(time.monotonic())
            if result is not None:
                self._finish(result, self._end_window())
        elif self._active and self._auto_wanted and self._retries.due(time.monotonic()) \
                and self._reads():
            self._retries.due_s = None
            self._start()                       # on_activate's, after its wait
        tracker = self._tracker
        if tracker is not None and tracker.version != self._published_version and \
                time.monotonic() - self._published_at >= TRACK_PUBLISH_PERIOD_S:
            self._publish()

    def _end_window(self) -> Optional[Future]:
        window, self._window = self._window, None
        if window is not None:
            window.close()
        self._stream.calibration = None
        self._idle_timer()
        request, self._request = self._request, None
        return request

    def _finish(self, result: CalibrationResult, request: Optional[Future]) -> None:
        auto = self._auto
        message = result.describe()
        if result.ok:
            if self._auto_wanted:
                self._auto_wanted = False
                refused = self._retries.reset()
                if refused:
                    message += f' (after {refused} refused automatic attempts)'
            self._stream.set_gyro_bias(result.bias)
            if self._tracker is not None:
                # Its 0.1 m/s^2 rule holds around this accelerometer's g, not the standard one.
                self._tracker.set_gravity(result.accel_norm)
            self.source, self.calibrated_at = 'yes', time.time()
            self._set_parameter(result.bias)
            message += self._save(result)
            self._publish()
            self._log.info(message)
        elif auto:
            # Once per run of refusals; the rest are counted in /diagnostics.
            if self._retries.refuse(time.monotonic()):
                self._log.warning(
                    f'calibration {message}; calibration.on_activate tries again after '
                    f'{self._retries.first_s:g} s, then waits twice as long each time (up to '
                    f'{self._retries.max_s:g} s); refusals are counted in /diagnostics')
            else:
                self._log.debug(f'calibration {message}')
        else:
            self._log.warning(f'calibration {message}')
        if request is not None:
            request.set_result((result.ok, message))
        if not result.ok and self._auto_wanted and self._active:
            self._retries.plan(time.monotonic())     # also after an operator's that took over
            self._timer.reset()

    def _save(self, result: CalibrationResult) -> str:
        if not self._path:
            return ''
        stored = StoredCalibration(result.bias, self.calibrated_at, result.samples,
                                   result.stddev, self._frame_id, self._axes, result.accel_norm)
        try:
            write_calibration(self._path, stored)
        except CalibrationFileError as exc:
            self._log.warning(str(exc))
            return f'; not saved: {exc}'
        return f'; saved to {self._path}'

    def _abort(self, reason: str) -> None:
        request = self._request
        self._end_window()
        if request is not None and not request.done():
            request.set_result((False, f'refused: {reason}'))

    # -- lifecycle --------------------------------------------------------------------------
    def on_activate(self, reading=None) -> None:
        """
        Allow calibrations; start one when ``calibration.on_activate`` asks, once reading starts.

        :param reading: the :class:`~imu_bridge.subscriber_wait.SubscriberWait` that starts
            reading (``qos.wait_for_subscriber``: maybe later), or None when it has started.
        """
        self._active = True
        self._reading = reading
        if self._on_activate:
            self._auto_wanted = True
            self._retries.reset()
            if self._reads():
                self._start()
            else:               # a window now would only count 'too few samples'
                self._retries.due_s = time.monotonic()
                self._timer.reset()

    def _reads(self) -> bool:
        reading = self._reading
        return reading is None or reading.waiting_s() is None

    def on_deactivate(self) -> None:
        """End a running calibration (refused: no more samples come)."""
        self._active = False
        self._auto_wanted = False
        self._retries.reset()
        if self._window is not None:
            self._abort('the node was deactivated')
        self._idle_timer()

    def destroy(self) -> None:
        """Release the entities; a waiting caller is answered."""
        self._active = False
        pending = self._request is not None
        self._abort('the node is being cleaned up')
        self._stream.tracker = None
        node = self._node
        node.destroy_timer(self._timer)
        node.destroy_publisher(self._pub)
        if not pending:
            # A caller's task still has to send its answer through this service: it goes with
            # the node (only a shutdown or an error can end an active calibration this way).
            node.destroy_service(self._service)

    # -- diagnostics ------------------------------------------------------------------------
    def diagnostic_values(self, now_s: float) -> Dict[str, str]:
        """Return the diagnostics key-values of the gyro bias."""
        if self.source in ('yes', 'from file'):
            age = 'unknown' if self.calibrated_at is None \
                else f'{max(now_s - self.calibrated_at, 0.0):.0f}'
        else:
            age = 'never'
        values = {
            'gyro bias (rad/s)': ' '.join(f'{b:+.5f}' for b in self.bias),
            'calibrated': self.source,
            'calibration age (s)': age,
        }
        if self._window is not None:
            values['calibrating'] = 'yes'
        if self._on_activate:
            values['automatic calibrations refused'] = str(self._retries.refused)
        if self._tracker is not None:       # a tracker that never accepts shows here
            values['tracking samples accepted'] = str(self._tracker.accepted)
        return values

    def warning(self) -> str:
        """Return why the bias deserves a WARN, or ''."""
        if self.source == 'no' and (self._on_activate or self._tracker is not None):
            asked = 'calibration.on_activate' if self._on_activate \
                else 'calibration.track_when_still'
            return f'gyro not calibrated ({asked} is set)'
        return ''
