"""Top-level entry points: start a session for a protocol on a rig, run it, resume it."""

from __future__ import annotations

import getpass
from dataclasses import asdict
from pathlib import Path
from typing import Any

from labrig.errors import ArchiveError
from labrig.protocols._limits import reported_limits
from labrig.protocols._operator import TerminalOperator, WorldOperator
from labrig.protocols._runner import Progress, Runner, dry_run
from labrig.protocols._spec import ProtocolSpec, check_against_devices, check_against_rig, parse_protocol
from labrig.rig import RigConfig, open_rig, parse_rig


def _operator_for(rig: Any, operator: Any, spec: ProtocolSpec) -> Any:
    if operator is not None:
        return operator
    if rig.world is None:
        return TerminalOperator()
    # On the simulated rig every skin site of a subject is the world's simulated skin.
    aliases = {sid: "skin" for sid, s in spec.samples.items() if s.kind == "subject"}
    return WorldOperator(rig.world, aliases=aliases)


def check_simulated_devices(spec: ProtocolSpec, rig_config: RigConfig) -> None:
    """For a dry run on a simulated rig: open it (nothing real moves) and check every step against what its
    devices report (:func:`check_against_devices`). A real rig's devices are checked when the run opens it."""
    rig = open_rig(rig_config, session_kind=spec.session_kind)
    try:
        check_against_devices(spec, reported_limits(rig))
    finally:
        rig.close()


def start_session(spec: ProtocolSpec, rig: Any, path: str | Path | None, *, operator_name: str | None = None,
                  memory: bool = False) -> Any:
    """Create the session (HDF5 at ``path``, or in memory) laid out with the protocol's steps."""
    from labrig.session import MemorySession, create_session

    world = rig.world
    kw: dict[str, Any] = dict(
        protocol=spec.name, protocol_text=spec.text, operator=operator_name or getpass.getuser(),
        rig_toml=rig.config.text, steps=[s.id for s in spec.steps],
        sim_config=None if world is None else world.config.to_toml(),
        seed=None if world is None else int(world.config.seed),
    )
    session = MemorySession(**kw) if memory or path is None else create_session(path, **kw)
    for name, ident in rig.identities().items():
        session.add_instrument(name, asdict(ident))
    for sid, sample in spec.samples.items():
        session.add_sample(sid, sample.kind, **sample.attrs)
    record_camera_noise(session, rig.config)
    return session


def record_camera_noise(session: Any, rig_config: RigConfig) -> bool:
    """Record the camera's noise calibration as the rig states it (``[devices.CAMERA.noise]``) as the session's
    "camera" calibration (K at unit gain, read noise, source); the translucency tools
    (:func:`labrig.pipeline.camera_noise`) and the PSF fit model the pixel noise from it. A session that has one
    keeps it (a resume, or one recorded otherwise); a rig that states none records nothing. True if recorded."""
    noise = rig_config.camera_noise
    if noise is None or session.calibration("camera") is not None:
        return False
    session.set_calibration("camera", noise.calibration(rig_config.camera))
    return True


def run_protocol(spec: ProtocolSpec, rig_config: RigConfig, path: str | Path | None, *, operator: Any = None,
                 operator_name: str | None = None, progress: bool = True, memory: bool = False,
                 handle_sigint: bool = True) -> Any:
    """Open the rig, run the protocol into a new session, close the rig; returns the (open) session."""
    check_against_rig(spec, rig_config)
    rig = open_rig(rig_config, session_kind=spec.session_kind)
    try:
        check_against_devices(spec, reported_limits(rig))  # before the session is created or anything moves
        session = start_session(spec, rig, path, operator_name=operator_name, memory=memory)
        _, frames, seconds = dry_run(spec)
        runner = Runner(spec, rig, session, _operator_for(rig, operator, spec),
                        progress=Progress(frames, seconds) if progress else None, handle_sigint=handle_sigint)
        try:
            runner.run()
        except BaseException:
            session.close()  # consolidated, with the abort and its reason recorded
            raise
        return session
    finally:
        rig.close()


def resume_protocol(path: str | Path, *, operator: Any = None, progress: bool = True,
                    handle_sigint: bool = True) -> Any:
    """Continue a session at its first unfinished step, with the rig and protocol it recorded."""
    from labrig.session import open_session

    session = open_session(path, mode="a")
    if session.status == "complete":
        return session
    try:
        return _resume(session, path, operator=operator, progress=progress, handle_sigint=handle_sigint)
    except BaseException:
        session.close()
        raise


def _resume(session: Any, path: str | Path, *, operator: Any, progress: bool, handle_sigint: bool) -> Any:
    spec = parse_protocol(session.protocol_text, f"{path}:/session/protocol")
    # The rig the session recorded is read leniently: a key a newer labrig no longer accepts must not stop
    # the session from resuming.
    rig_config = parse_rig(session.rig_toml, f"{path}:/session/rig", stored=True)
    check_against_rig(spec, rig_config)
    world_config = None
    if session.sim_config:
        from importlib import import_module

        world_config = import_module("labrig.sim.config").WorldConfig.from_toml(session.sim_config)
    rig = open_rig(rig_config, session_kind=spec.session_kind, world_config=world_config)
    try:
        before = {n: (i.get("model"), i.get("serial")) for n, i in session.instruments().items()}
        for name, ident in rig.identities().items():
            if name in before and before[name] != (ident.model, ident.serial):
                raise ArchiveError(f"device {name} is now {ident.model} s/n {ident.serial}, but the session was "
                                   f"recorded with {before[name][0]} s/n {before[name][1]}; reconnect that "
                                   "device to resume", path=str(path))
        check_against_devices(spec, reported_limits(rig))
        # A kill while the session was being laid out can leave instruments or samples unrecorded.
        for name, ident in rig.identities().items():
            if name not in before:
                session.add_instrument(name, asdict(ident))
        known = session.samples()
        for sid, sample in spec.samples.items():
            if sid not in known:
                session.add_sample(sid, sample.kind, **sample.attrs)
        record_camera_noise(session, rig_config)  # a kill before start_session recorded it
        session.set_status("running")
        _, frames, seconds = dry_run(spec)
        runner = Runner(spec, rig, session, _operator_for(rig, operator, spec),
                        progress=Progress(frames, seconds) if progress else None, handle_sigint=handle_sigint)
        runner.run()
        return session
    finally:
        rig.close()
