"""insreplay replay engine: read flight logs, run INS/baro/GNSS integration, report accuracy.

Conventions (written once, used everywhere in ``replay`` and ``synth``)
-----------------------------------------------------------------------
Frames
    ``n``  navigation frame: local-level North-East-Down (NED) at the vehicle position on WGS-84.
    ``b``  body frame: Forward-Right-Down (FRD), the IMU's sensing axes.
    ``e``  Earth-centred Earth-fixed (ECEF); ``i`` inertial.
    ROS 2 messages use REP-103 axes (body FLU, world ENU); MAVLink uses FRD / NED. Formats convert
    at their edge (``replay.formats``); nothing inside sees FLU or ENU.

Paper axes
    The source paper (Trudy MAI no. 117) uses the Russian geographic trihedron X north, Y up,
    Z east. Mapping to NED: ``X = N``, ``Y = -D``, ``Z = E``. Its attitude error order (roll, yaw,
    pitch) and its height row are mapped where the measurement and state models are declared.

Names
    A vector carries its frame as a suffix (``velocity_n``, ``gyro_b``, ``accel_b``); a rotation
    matrix ``mat_ab`` maps frame-b coordinates to frame a (``v_a = mat_ab @ v_b``); a quaternion
    ``quat_nb`` is the same rotation, scalar first ``[w, x, y, z]``. Euler angles are
    ``roll, pitch, yaw`` (ZYX, yaw about down, from north towards east).

Units
    SI throughout: metres, seconds, m/s, m/s^2, rad, rad/s, Pa, kelvin. Angles are radians
    inside; degrees appear only at the edges (files, command line, reports). Latitude and
    longitude are radians in arrays unless a name ends in ``_deg``.

Heights
    Every height names its datum: ``height_ell_m`` above the WGS-84 ellipsoid (NavSatFix, the
    navigation equations) or ``height_msl_m`` above mean sea level (MAVLink GPS messages,
    DataFlash ``GPS.Alt``, the standard atmosphere). They differ by the geoid undulation,
    ``height_ell = height_msl + undulation``.

Time
    One clock: float64 seconds of vehicle time since boot. Streams are columnar arrays with a
    ``t`` column; there is no Python object per sample.

IMU samples
    An IMU sample stamped ``t_k`` is either an *interval average* over ``(t_{k-1}, t_k]``
    (``delta_theta / dt`` and ``delta_v / dt``, what the synthesizer writes) or a *point sample*
    at ``t_k`` (typical of third-party logs); the IMU stream states which.
"""

__version__ = "0.1.0"
