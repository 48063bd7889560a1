"""``serve --robot-backend sim|kortex|ros``: the arm's flags, the backend they build, and the
servo's safety options (the collision envelope, on by default, and the reduced speed).

The simulated arm is the default. ``kortex`` drives a Kinova Gen3 through Kinova's Kortex API
(:mod:`robot.backends.kortex`), ``ros`` any ROS 2 arm through MoveIt Servo over rosbridge
(:mod:`robot.backends.ros`); each imports its optional package only when chosen.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

from robot.backends.base import RobotBackend
from robot.collision import EnvelopeConfig
from robot.model import RobotModel
from robot.servo import ServoConfig

BACKENDS = ("sim", "kortex", "ros")
#: ISO 10218-1's reduced speed: the effector at most 250 mm/s.
REDUCED_SPEED_MPS = 0.25

BackendFactory = Callable[[RobotModel], RobotBackend]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The backend's flags (every one with a default)."""
    from robot.backends import kortex, ros

    parser.add_argument(
        "--robot-backend",
        choices=BACKENDS,
        default="sim",
        help="the arm: the simulated one (default), a Kinova Gen3 through Kortex, or a ROS 2 "
        "arm through MoveIt Servo over rosbridge",
    )
    k = parser.add_argument_group("Kinova Gen3 (--robot-backend kortex)")
    kd = kortex.KortexConfig()
    k.add_argument("--kortex-address", default=kd.address, help="the arm's IP address")
    k.add_argument("--kortex-username", default=kd.username, help="Kortex user")
    k.add_argument("--kortex-password", default=kd.password, help="its password (default Kinova's)")
    k.add_argument(
        "--kortex-session-timeout",
        type=float,
        default=kd.session_timeout_s,
        help="session inactivity timeout, s",
    )
    k.add_argument(
        "--kortex-connection-timeout",
        type=float,
        default=kd.connection_timeout_s,
        help="connection inactivity timeout, s (the arm stops if this process goes silent)",
    )
    k.add_argument(
        "--kortex-command",
        choices=kortex.COMMAND_MODES,
        default=kd.command,
        help="JointSpeeds (joint) or a tool-frame TwistCommand (twist)",
    )
    k.add_argument(
        "--kortex-rate", type=float, default=kd.rate_hz, help="commands per second (about 40)"
    )
    r = parser.add_argument_group("ROS 2 / MoveIt Servo (--robot-backend ros)")
    rd = ros.RosConfig()
    r.add_argument("--ros-host", default=rd.host, help="rosbridge's address")
    r.add_argument("--ros-port", type=int, default=rd.port, help="rosbridge's port")
    r.add_argument(
        "--ros-command",
        choices=ros.COMMAND_MODES,
        default=rd.command,
        help="TwistStamped on the twist topic, PoseStamped on the pose topic, or JointJog on "
        "the joint topic (the only one that keeps the servo's joint motion: see README)",
    )
    r.add_argument("--ros-twist-topic", default=rd.twist_topic, help="Servo's delta-twist input")
    r.add_argument("--ros-joint-topic", default=rd.joint_topic, help="Servo's joint-jog input")
    r.add_argument("--ros-pose-topic", default=rd.pose_topic, help="Servo's pose input")
    r.add_argument("--ros-joint-states", default=rd.joint_state_topic, help="joint state topic")
    r.add_argument("--ros-base-frame", default=rd.base_frame_id, help="the base's frame id")
    r.add_argument(
        "--ros-effector-frame", default=rd.effector_frame_id, help="the effector's frame id"
    )
    r.add_argument(
        "--ros-twist-frame",
        choices=ros.TWIST_FRAMES,
        default=rd.twist_frame,
        help="the frame the twist is expressed in (its header's frame id)",
    )
    r.add_argument(
        "--ros-rate", type=float, default=rd.rate_hz, help="messages per second (at least 20)"
    )
    r.add_argument("--ros-joint-prefix", default=rd.joint_prefix, help="joint name prefix")
    r.add_argument(
        "--ros-joint-state-timeout",
        type=float,
        default=rd.joint_state_timeout_s,
        help="joint states older than this (s) stop the arm and are a fault (0.2: ten periods "
        "at 50 Hz; raise it for a slower joint_states)",
    )
    s = parser.add_argument_group("the servo's safety options (every backend)")
    s.add_argument(
        "--collision-envelope",
        choices=("on", "off"),
        default="on",
        help="slow motion that closes a distance of the arm to itself or the table below 2 cm, "
        "stop it at 1 cm (default on)",
    )
    s.add_argument(
        "--reduced-speed",
        action="store_true",
        help=f"effector at most {REDUCED_SPEED_MPS * 1000:.0f} mm/s (ISO 10218-1's reduced "
        "speed), for sessions with a person close to the arm",
    )
    s.add_argument(
        "--tool-length",
        type=float,
        default=0.0,
        metavar="M",
        help="with --reduced-speed: the tool's farthest point (a gripper's fingertips) is this "
        "far from the effector frame, m, and the cap holds there (default 0: the flange)",
    )


def backend_factory(args: argparse.Namespace) -> BackendFactory | None:
    """What builds the chosen arm (None: the simulated arm).

    Raises:
        robot.errors.InvalidServoConfig: a flag's value out of range.
    """
    choice = getattr(args, "robot_backend", "sim")
    if choice == "kortex":
        from robot.backends.kortex import KortexArm, KortexConfig

        kcfg = KortexConfig(
            address=args.kortex_address,
            username=args.kortex_username,
            password=args.kortex_password,
            session_timeout_s=args.kortex_session_timeout,
            connection_timeout_s=args.kortex_connection_timeout,
            command=args.kortex_command,
            rate_hz=args.kortex_rate,
        )
        return lambda robot: KortexArm(robot, kcfg)
    if choice == "ros":
        from robot.backends.ros import RosConfig, RosServoArm

        rcfg = RosConfig(
            host=args.ros_host,
            port=args.ros_port,
            command=args.ros_command,
            twist_topic=args.ros_twist_topic,
            pose_topic=args.ros_pose_topic,
            joint_topic=args.ros_joint_topic,
            joint_state_topic=args.ros_joint_states,
            base_frame_id=args.ros_base_frame,
            effector_frame_id=args.ros_effector_frame,
            twist_frame=args.ros_twist_frame,
            rate_hz=args.ros_rate,
            joint_prefix=args.ros_joint_prefix,
            joint_state_timeout_s=args.ros_joint_state_timeout,
        )
        return lambda robot: RosServoArm(robot, rcfg)
    return None


def servo_config(args: argparse.Namespace) -> ServoConfig:
    """The servo's parameters from the flags: the collision envelope with the layout's table
    (in the base frame), the reduced speed."""
    from app.experiment.layout import DEFAULT_WAND_LENGTH_M, default_layout

    envelope = None
    if getattr(args, "collision_envelope", "on") == "on":
        # The base and the table do not depend on the wand's length (None: the design's).
        wand = args.wand_length if args.wand_length is not None else DEFAULT_WAND_LENGTH_M
        layout = default_layout(args.robot, wand)
        envelope = EnvelopeConfig.with_table(layout.T_world_base, layout.box.table_z_m)
    reduced = REDUCED_SPEED_MPS if getattr(args, "reduced_speed", False) else None
    tool = float(getattr(args, "tool_length", 0.0))
    return ServoConfig(envelope=envelope, reduced_speed_mps=reduced, tool_length_m=tool)
