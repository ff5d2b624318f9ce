"""Who changes the sample, switches the room illumination, moves the laser spot and presses a glass slide.

On a real bench that is a person at the terminal (:class:`TerminalOperator`); on the simulated rig it is a
scripted changer acting on the simulated world (:class:`WorldOperator`). The protocol code is the same.
"""

from __future__ import annotations

import sys
from typing import Any, Protocol

from labrig.errors import ConfigError


class Operator(Protocol):
    def change_sample(self, sample: str, prompt: str = "") -> None: ...

    def illumination(self, on: bool) -> None: ...

    def lens_cap(self, on: bool) -> None: ...

    def spot_position(self, line: str, xy_mm: tuple[float, float]) -> None: ...

    def ask_resume(self, reason: str) -> bool: ...

    def pressure(self, sample: str, on: bool, prompt: str = "") -> None: ...


class TerminalOperator:
    """Asks the person at the bench, on the terminal. Needs an interactive standard input."""

    def __init__(self, stream_in: Any = None, stream_out: Any = None) -> None:
        self.inp = stream_in or sys.stdin
        self.out = stream_out or sys.stderr

    def _ask(self, text: str) -> str:
        if not getattr(self.inp, "isatty", lambda: False)():
            raise ConfigError(f"the protocol needs the operator to: {text}; run it from a terminal "
                              "(standard input is not interactive)")
        print(f"\n>>> {text}", file=self.out, flush=True)
        return self.inp.readline().strip().lower()

    def change_sample(self, sample: str, prompt: str = "") -> None:
        self._ask(prompt or f"put sample {sample!r} in view, then press Enter")

    def illumination(self, on: bool) -> None:
        self._ask(f"switch the polarized illumination {'ON' if on else 'OFF'}, then press Enter")

    def lens_cap(self, on: bool) -> None:
        self._ask(f"{'put the lens cap ON' if on else 'take the lens cap OFF'}, then press Enter")

    def spot_position(self, line: str, xy_mm: tuple[float, float]) -> None:
        self._ask(f"move the {line} laser spot to x={xy_mm[0]:.2f} mm, y={xy_mm[1]:.2f} mm, then press Enter")

    def ask_resume(self, reason: str) -> bool:
        ans = self._ask(f"paused ({reason}); lasers are off. [r]esume or [a]bort?")
        return ans.startswith("r")

    def pressure(self, sample: str, on: bool, prompt: str = "") -> None:
        self._ask(prompt or (f"press a clear glass slide on {sample!r} and hold it, then press Enter" if on else
                             f"lift the glass slide off {sample!r}, then press Enter"))


class WorldOperator:
    """The simulated rig's scripted changer: acts on the simulated world instead of asking a person.

    ``resume_answers`` scripts the answers to pause prompts (default: abort), for tests.
    """

    def __init__(self, world: Any, *, resume_answers: list[bool] | None = None,
                 aliases: dict[str, str] | None = None) -> None:
        self.world = world
        self.resume_answers = list(resume_answers or [])
        self.aliases = dict(aliases or {})  # protocol sample id -> world sample id (subject sites -> "skin")
        self.log: list[tuple[str, Any]] = []

    def change_sample(self, sample: str, prompt: str = "") -> None:
        self.world.set_sample(self.aliases.get(sample, sample))
        self.log.append(("sample", sample))

    def illumination(self, on: bool) -> None:
        self.world.set_illumination(on)
        self.log.append(("illumination", on))

    def lens_cap(self, on: bool) -> None:
        self.world.set_lens_cap(on)
        self.log.append(("lens_cap", on))

    def spot_position(self, line: str, xy_mm: tuple[float, float]) -> None:
        self.world.set_laser(line, spot_mm=xy_mm)
        self.log.append(("spot", (line, xy_mm)))

    def ask_resume(self, reason: str) -> bool:
        return self.resume_answers.pop(0) if self.resume_answers else False

    def pressure(self, sample: str, on: bool, prompt: str = "") -> None:
        """Press a glass slide on the sample in view (the world's pressure blanching: less blood under the
        glass, the glass's attenuation, and the subject moving a little), or lift it."""
        self.world.press_glass(bool(on))
        self.log.append(("pressure", (sample, bool(on))))
