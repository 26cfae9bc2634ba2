"""The hand's I2C boards: a YAML description and ``HandBoards``, which drives them.

Hardware (the paper's Fig. 3): a driver board with AD5696R quad 16-bit DACs feeding
power amplifiers, one channel per finger motor, and a measurement board with ADS1115
16-bit delta-sigma ADCs reading each finger's position sensor through unity-gain
buffers. Five fingers need two chips of each kind (4 + 1 channels).

The board file (``config/board_example.yaml`` is a complete, commented one) names the
bus, the chips, which channel is which finger, the amplifier mapping
(:class:`AmplifierMap`), the I/O retry policy (:class:`IoPolicy`) and the calibration.
How I2C errors are retried and reported, and why a dead chip cannot stall the 100 Hz
loop: see :class:`HandBoards`. The file's format and the timing budget at 100 Hz:
see docs/hand.md#wiring-the-boards.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

from node_common.hand_graph import FINGER_NAMES

from hand_driver import ad5696r, ads1115
from hand_driver.calibration import FingerCalibration
from hand_driver.errors import HandDriverError, read_yaml_mapping
from hand_driver.i2c_bus import SMBusLike, open_smbus

T = TypeVar("T")

_ERRNO_HINTS = {
    121: "no acknowledge: the chip is absent, unpowered, or at another address",
    110: "bus timeout: SDA or SCL held low, or a conversion that never finished",
}


@dataclass(frozen=True)
class AmplifierMap:
    """Normalised command in [-1, 1] <-> DAC code, bipolar around ``zero_code``.

    The amplifiers are bipolar around the DAC's mid-scale, so a normalised command ``u``
    in [-1, 1] becomes ``code = zero_code + polarity * u * span_code`` (rounded), and
    ``u = 0`` is mid-scale: no drive. The board file's ``relax_command`` is the safe
    state's command (0: motors off, the fingers relax open). A code outside
    ``zero_code +- span_code`` is never written: commands are clipped to [-1, 1] and the
    code is clamped again after rounding.
    """

    zero_code: int = 32768
    span_code: int = 32767

    def __post_init__(self) -> None:
        if self.span_code <= 0:
            raise HandDriverError(f"amplifier span_code must be > 0, got {self.span_code}")
        lo, hi = self.zero_code - self.span_code, self.zero_code + self.span_code
        if lo < 0 or hi > ad5696r.CODE_MAX:
            raise HandDriverError(
                f"amplifier zero_code {self.zero_code} +- span_code {self.span_code} spans codes "
                f"{lo}..{hi}, outside the DAC's 0..{ad5696r.CODE_MAX}; reduce span_code"
            )

    def code(self, command: float, polarity: int = 1) -> int:
        """DAC code for ``command`` (clipped to [-1, 1]); always inside ``zero +- span``."""
        u = min(1.0, max(-1.0, command))
        code = round(self.zero_code + polarity * u * self.span_code)
        return min(self.zero_code + self.span_code, max(self.zero_code - self.span_code, code))

    def command(self, code: int, polarity: int = 1) -> float:
        """Normalised command a code stands for."""
        return polarity * (code - self.zero_code) / self.span_code


@dataclass(frozen=True)
class IoPolicy:
    """Retry limits of the I2C layer."""

    attempts_per_transfer: int = 3
    retry_budget_per_cycle: int = 6
    retry_backoff_s: float = 0.0005
    conversion_poll_limit: int = 20

    def __post_init__(self) -> None:
        if self.attempts_per_transfer < 1:
            raise HandDriverError("io.attempts_per_transfer must be >= 1")
        if self.retry_budget_per_cycle < 0:
            raise HandDriverError("io.retry_budget_per_cycle must be >= 0")
        if not (math.isfinite(self.retry_backoff_s) and 0.0 <= self.retry_backoff_s <= 0.01):
            raise HandDriverError("io.retry_backoff_s must be in 0..0.01 s (it stalls the loop)")
        if self.conversion_poll_limit < 1:
            raise HandDriverError("io.conversion_poll_limit must be >= 1")


@dataclass(frozen=True)
class FingerChannels:
    """Where one finger is wired."""

    finger: str
    dac: str
    dac_channel: str
    adc: str
    adc_channel: int
    calibration: FingerCalibration
    polarity: int = 1


@dataclass(frozen=True)
class BoardDescription:
    """Everything ``HandBoards`` needs to know about the hardware."""

    bus: int
    dac_addresses: Mapping[str, int]
    adc_addresses: Mapping[str, int]
    fingers: tuple[FingerChannels, ...]
    dac_vref_v: float = ad5696r.INTERNAL_REFERENCE_V
    dac_gain: int = 1
    dac_internal_reference: bool = True
    adc_full_scale_v: float = 4.096
    adc_data_rate_sps: int = 860
    amplifier: AmplifierMap = field(default_factory=AmplifierMap)
    relax_command: float = 0.0
    io: IoPolicy = field(default_factory=IoPolicy)
    source: str = "<board description>"

    def __post_init__(self) -> None:
        where = self.source
        if tuple(f.finger for f in self.fingers) != FINGER_NAMES:
            raise HandDriverError(f"{where}: fingers must be exactly {list(FINGER_NAMES)}")
        if not -1.0 <= self.relax_command <= 1.0:
            raise HandDriverError(f"{where}: relax_command must be in [-1, 1]")
        addresses = list(self.dac_addresses.values()) + list(self.adc_addresses.values())
        if len(set(addresses)) != len(addresses):
            raise HandDriverError(f"{where}: two chips share an I2C address")
        for name, address in self.dac_addresses.items():
            if address not in ad5696r.ADDRESSES:
                raise HandDriverError(
                    f"{where}: DAC {name} at 0x{address:02x}; an AD5696R answers at 0x0C..0x0F"
                )
        for name, address in self.adc_addresses.items():
            if address not in ads1115.ADDRESSES:
                raise HandDriverError(
                    f"{where}: ADC {name} at 0x{address:02x}; an ADS1115 answers at 0x48..0x4B"
                )
        ads1115.pga_bits(self.adc_full_scale_v)
        ads1115.data_rate_bits(self.adc_data_rate_sps)
        seen_dac: dict[tuple[str, str], str] = {}
        seen_adc: dict[tuple[str, int], str] = {}
        for f in self.fingers:
            if f.dac not in self.dac_addresses:
                raise HandDriverError(
                    f"{where}: {f.finger} uses DAC {f.dac!r}, not in {sorted(self.dac_addresses)}"
                )
            if f.adc not in self.adc_addresses:
                raise HandDriverError(
                    f"{where}: {f.finger} uses ADC {f.adc!r}, not in {sorted(self.adc_addresses)}"
                )
            if f.dac_channel not in ad5696r.CHANNELS:
                raise HandDriverError(f"{where}: {f.finger}.dac_channel must be one of A, B, C, D")
            if f.adc_channel not in range(4):
                raise HandDriverError(f"{where}: {f.finger}.adc_channel must be 0..3")
            if f.polarity not in (1, -1):
                raise HandDriverError(f"{where}: {f.finger}.polarity must be 1 or -1")
            pairs = ((seen_dac, (f.dac, f.dac_channel)), (seen_adc, (f.adc, f.adc_channel)))
            for seen, key in pairs:
                if key in seen:
                    raise HandDriverError(
                        f"{where}: {f.finger} and {seen[key]} share channel {key[1]} of {key[0]}"
                    )
                seen[key] = f.finger
            hi_v = max(f.calibration.sensor_range_v)
            if hi_v > self.adc_full_scale_v:
                raise HandDriverError(
                    f"{where}: {f.finger}'s sensor reaches {hi_v} V, above the ADC's "
                    f"{self.adc_full_scale_v} V full scale; choose a larger adc.full_scale_v"
                )


def _address(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise HandDriverError(
            f"{where}: I2C address must be an integer such as 0x48, got {value!r}"
        )
    return value


def _section(document: Mapping[str, Any], key: str, where: str, known: set[str]) -> dict[str, Any]:
    section = document.get(key, {})
    if not isinstance(section, Mapping):
        raise HandDriverError(f"{where}: '{key}' must be a mapping")
    unknown = sorted(set(section) - known)
    if unknown:
        raise HandDriverError(
            f"{where}: unknown key(s) {unknown} in '{key}'; known: {sorted(known)}"
        )
    return dict(section)


def board_from_mapping(
    document: Mapping[str, Any], source: str = "<board description>"
) -> BoardDescription:
    """Validate and convert a parsed board file."""
    where = source
    top_known = {"bus", "dac", "adc", "amplifier", "relax_command", "io", "fingers"}
    unknown = sorted(set(document) - top_known)
    if unknown:
        raise HandDriverError(
            f"{where}: unknown top-level key(s) {unknown}; known: {sorted(top_known)}"
        )
    for key in ("bus", "dac", "adc", "fingers"):
        if key not in document:
            raise HandDriverError(f"{where}: missing '{key}'")
    dac = _section(document, "dac", where, {"vref_v", "gain", "internal_reference", "chips"})
    adc = _section(document, "adc", where, {"full_scale_v", "data_rate_sps", "chips"})
    amp = _section(document, "amplifier", where, {"zero_code", "span_code"})
    io = _section(document, "io", where, {"attempts_per_transfer", "retry_budget_per_cycle",
                                          "retry_backoff_s", "conversion_poll_limit"})
    fingers = _finger_channels(document["fingers"], where)
    try:
        return BoardDescription(
            bus=int(document["bus"]),
            dac_addresses={str(k): _address(v, f"{where}: dac.chips.{k}")
                           for k, v in dict(dac.get("chips", {})).items()},
            adc_addresses={str(k): _address(v, f"{where}: adc.chips.{k}")
                           for k, v in dict(adc.get("chips", {})).items()},
            fingers=fingers,
            dac_vref_v=float(dac.get("vref_v", ad5696r.INTERNAL_REFERENCE_V)),
            dac_gain=int(dac.get("gain", 1)),
            dac_internal_reference=bool(dac.get("internal_reference", True)),
            adc_full_scale_v=float(adc.get("full_scale_v", 4.096)),
            adc_data_rate_sps=int(adc.get("data_rate_sps", 860)),
            amplifier=AmplifierMap(**amp),
            relax_command=float(document.get("relax_command", 0.0)),
            io=IoPolicy(**io),
            source=source,
        )
    except HandDriverError as exc:
        if str(exc).startswith(where):
            raise
        raise HandDriverError(f"{where}: {exc}") from None
    except (TypeError, ValueError) as exc:
        raise HandDriverError(f"{where}: {exc}") from None


def _finger_channels(fingers_doc: Any, where: str) -> tuple[FingerChannels, ...]:
    """The ``fingers`` section: exactly the five fingers, each fully wired and calibrated."""
    if not isinstance(fingers_doc, Mapping):
        raise HandDriverError(f"{where}: 'fingers' must map finger names to their channels")
    missing = [n for n in FINGER_NAMES if n not in fingers_doc]
    stray = sorted(set(fingers_doc) - set(FINGER_NAMES))
    if missing or stray:
        raise HandDriverError(
            f"{where}: 'fingers' needs exactly {list(FINGER_NAMES)}; "
            f"missing {missing}, unknown {stray}"
        )
    finger_known = {"dac", "dac_channel", "adc", "adc_channel", "polarity", "calibration"}
    fingers = []
    for name in FINGER_NAMES:
        entry = fingers_doc[name]
        if not isinstance(entry, Mapping):
            raise HandDriverError(f"{where}: fingers.{name} must be a mapping")
        unknown = sorted(set(entry) - finger_known)
        absent = sorted({"dac", "dac_channel", "adc", "adc_channel", "calibration"} - set(entry))
        if unknown or absent:
            raise HandDriverError(
                f"{where}: fingers.{name}: unknown key(s) {unknown}, missing {absent}"
            )
        calibration = entry["calibration"]
        if not isinstance(calibration, Mapping):
            raise HandDriverError(f"{where}: fingers.{name}.calibration must be a mapping")
        try:
            fingers.append(FingerChannels(
                finger=name,
                dac=str(entry["dac"]),
                dac_channel=str(entry["dac_channel"]).upper(),
                adc=str(entry["adc"]),
                adc_channel=int(entry["adc_channel"]),
                polarity=int(entry.get("polarity", 1)),
                calibration=FingerCalibration.from_mapping(name, calibration),
            ))
        except HandDriverError as exc:
            raise HandDriverError(f"{where}: {exc}") from None
        except (TypeError, ValueError) as exc:
            raise HandDriverError(f"{where}: fingers.{name}: {exc}") from None
    return tuple(fingers)


def load_board(path: str) -> BoardDescription:
    """Read and validate a board file."""
    return board_from_mapping(read_yaml_mapping(path, "board"), source=str(path))


@dataclass
class BoardHealth:
    """Counters for ``/diagnostics``. ``level`` is "ok", "warn" (retries needed) or "error"."""

    transfers_ok: int = 0
    transfer_errors: int = 0
    implausible_readings: int = 0
    retries: int = 0
    failed_calls: int = 0
    consecutive_failed_calls: int = 0
    retries_last_call: int = 0
    last_error: str = ""
    errors_by_chip: dict[str, int] = field(default_factory=dict)

    @property
    def level(self) -> str:
        """Severity for a diagnostic status."""
        if self.consecutive_failed_calls:
            return "error"
        if self.retries_last_call:
            return "warn"
        return "ok"

    @property
    def message(self) -> str:
        """One line for a diagnostic status."""
        if self.consecutive_failed_calls:
            calls = self.consecutive_failed_calls
            return f"I2C failing ({calls} calls in a row): {self.last_error}"
        if self.retries_last_call:
            return f"I2C needed {self.retries_last_call} retries in the last call"
        return "boards answering"

    def key_values(self) -> dict[str, str]:
        """Counters as strings, ready for ``diagnostic_msgs/KeyValue``."""
        values = {
            "transfers_ok": str(self.transfers_ok),
            "transfer_errors": str(self.transfer_errors),
            "implausible_readings": str(self.implausible_readings),
            "retries": str(self.retries),
            "failed_calls": str(self.failed_calls),
            "consecutive_failed_calls": str(self.consecutive_failed_calls),
            "last_error": self.last_error,
        }
        values.update({f"errors.{chip}": str(n) for chip, n in sorted(self.errors_by_chip.items())})
        return values


class _ImplausibleReadingError(Exception):
    """A sensor voltage no finger position can produce (retried like a bus error)."""


class HandBoards:
    """Drives the boards of a ``BoardDescription`` over an SMBus-like bus.

    ``bus`` is an ``smbus2.SMBus`` (``HandBoards.open`` makes one) or
    ``hand_sim.emulated_i2c.EmulatedSMBus``; ``sleep`` is injectable so tests run
    without waiting. Call ``initialise()`` once before the loop.

    I2C errors: every transfer that raises ``OSError`` (NACK, timeout, a conversion that
    never ends) or returns an implausible sensor voltage is retried up to
    ``attempts_per_transfer`` times, drawing on a budget of ``retry_budget_per_cycle``
    retries shared by one ``write_commands`` / ``read_positions`` / ``relax`` call, so a
    dead chip cannot stall the 100 Hz loop for long. When either runs out the call raises
    ``HandDriverError``; the caller (the node) then relaxes the hand and keeps calling,
    which is how it recovers when the bus does. ``health()`` counts all of it for
    ``/diagnostics``.

    ``read_positions`` works in rounds, as an ADS1115 converts one input at a time: it
    starts one conversion on every ADC, waits one conversion time, then collects each
    (OS poll + Conversion read).
    """

    def __init__(
        self,
        board: BoardDescription,
        bus: SMBusLike,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.board = board
        self.bus = bus
        self._sleep = sleep
        self.dacs = {
            name: ad5696r.Ad5696r(bus, address, board.dac_vref_v, board.dac_gain)
            for name, address in board.dac_addresses.items()
        }
        self.adcs = {
            name: ads1115.Ads1115(
                bus,
                address,
                board.adc_full_scale_v,
                board.adc_data_rate_sps,
                board.io.conversion_poll_limit,
                sleep,
            )
            for name, address in board.adc_addresses.items()
        }
        self._health = BoardHealth()
        self._budget = 0
        self._retries_this_call = 0
        self.last_codes: tuple[int, ...] | None = None
        self.last_sensor_v: tuple[float, ...] | None = None

    @classmethod
    def open(cls, board: BoardDescription) -> HandBoards:
        """Open the real bus named in the board file and initialise the chips."""
        boards = cls(board, open_smbus(board.bus))
        try:
            boards.initialise()
        except HandDriverError:
            boards.close()
            raise
        return boards

    # --- public API -------------------------------------------------------------------
    def initialise(self) -> None:
        """Reference on, outputs powered, every finger relaxed and read back, sensors read.

        Raises ``HandDriverError`` when a chip does not answer, a readback differs from
        what was written (two chips strapped to one address, a wrong board file), or a
        sensor reads outside its calibrated range.
        """

        def setup() -> None:
            for name, dac in self.dacs.items():
                self._retrying(name, dac.address, "reference setup",
                               lambda dac=dac: dac.set_internal_reference(
                                   self.board.dac_internal_reference))
                self._retrying(name, dac.address, "power-up", dac.power_up_all)
            self._relax_all()
            for f in self.board.fingers:
                dac = self.dacs[f.dac]
                wanted = self.board.amplifier.code(self.board.relax_command, f.polarity)
                got = self._retrying(f.dac, dac.address, f"readback of {f.finger}",
                                     lambda dac=dac, ch=f.dac_channel: dac.read_input_code(ch))
                if got != wanted:
                    raise HandDriverError(
                        f"DAC {f.dac} (0x{dac.address:02x}) channel {f.dac_channel} read back "
                        f"{got} after writing {wanted} for {f.finger}; check that no other chip "
                        f"shares that address and that {self.board.source} matches the board"
                    )
            self._read_all()

        self._call(setup)

    def write_commands(self, commands: Sequence[float]) -> tuple[int, ...]:
        """Write five normalised commands (thumb..pinky) to the DACs; return the codes.

        Values are clipped to [-1, 1]; a NaN or infinite value rejects the whole call
        before anything is written.
        """
        if len(commands) != len(FINGER_NAMES):
            raise HandDriverError(f"need 5 commands (thumb..pinky), got {len(commands)}")
        bad = [n for n, u in zip(FINGER_NAMES, commands, strict=True) if not math.isfinite(u)]
        if bad:
            raise HandDriverError(f"commands for {bad} are not finite numbers; nothing was written")
        codes = tuple(
            self.board.amplifier.code(float(u), f.polarity)
            for u, f in zip(commands, self.board.fingers, strict=True)
        )

        def write() -> tuple[int, ...]:
            for f, code in zip(self.board.fingers, codes, strict=True):
                self._write_code(f, code)
            self.last_codes = codes
            return codes

        return self._call(write)

    def read_positions(self) -> tuple[float, ...]:
        """Five calibrated positions in [0, 1] (thumb..pinky)."""
        return self._call(self._read_all)

    def relax(self) -> None:
        """Safe state: write the relax command to every finger, trying all even if some fail."""
        self._call(self._relax_all)

    def health(self) -> BoardHealth:
        """A snapshot of the error counters."""
        h = self._health
        return BoardHealth(
            transfers_ok=h.transfers_ok,
            transfer_errors=h.transfer_errors,
            implausible_readings=h.implausible_readings,
            retries=h.retries,
            failed_calls=h.failed_calls,
            consecutive_failed_calls=h.consecutive_failed_calls,
            retries_last_call=h.retries_last_call,
            last_error=h.last_error,
            errors_by_chip=dict(h.errors_by_chip),
        )

    def close(self) -> None:
        """Close the bus (does not relax: call ``relax()`` first)."""
        self.bus.close()

    def __enter__(self) -> HandBoards:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # --- internals --------------------------------------------------------------------
    def _call(self, operation: Callable[[], T]) -> T:
        self._budget = self.board.io.retry_budget_per_cycle
        self._retries_this_call = 0
        try:
            result = operation()
        except HandDriverError as exc:
            self._health.failed_calls += 1
            self._health.consecutive_failed_calls += 1
            self._health.last_error = str(exc)
            raise
        finally:
            self._health.retries_last_call = self._retries_this_call
        self._health.consecutive_failed_calls = 0
        return result

    def _retrying(self, chip: str, address: int, what: str, transfer: Callable[[], T]) -> T:
        attempts = 0
        while True:
            try:
                result = transfer()
            except (OSError, _ImplausibleReadingError) as exc:
                attempts += 1
                self._health.errors_by_chip[chip] = self._health.errors_by_chip.get(chip, 0) + 1
                if isinstance(exc, OSError):
                    self._health.transfer_errors += 1
                else:
                    self._health.implausible_readings += 1
                if attempts >= self.board.io.attempts_per_transfer or self._budget <= 0:
                    raise HandDriverError(self._failure_message(chip, address, what, attempts,
                                                                exc)) from exc
                self._budget -= 1
                self._retries_this_call += 1
                self._health.retries += 1
                if self.board.io.retry_backoff_s:
                    self._sleep(self.board.io.retry_backoff_s)
                continue
            self._health.transfers_ok += 1
            return result

    def _failure_message(
        self, chip: str, address: int, what: str, attempts: int, exc: Exception
    ) -> str:
        if isinstance(exc, OSError):
            hint = _ERRNO_HINTS.get(exc.errno or 0, exc.strerror or str(exc))
            cause = f"{hint} (errno {exc.errno})"
            fix = (f"check power and wiring of {chip}, and that its address in "
                   f"{self.board.source} matches its address pins")
        else:
            cause = str(exc)
            fix = "check the sensor's wiring, or re-measure its calibration"
        return (f"{what} on {chip} (0x{address:02x}, bus {self.board.bus}) failed after "
                f"{attempts} attempt(s): {cause}; {fix}")

    def _write_code(self, f: FingerChannels, code: int) -> None:
        dac = self.dacs[f.dac]
        lo = self.board.amplifier.zero_code - self.board.amplifier.span_code
        hi = self.board.amplifier.zero_code + self.board.amplifier.span_code
        if not lo <= code <= hi:  # unreachable through AmplifierMap.code; kept as a last guard
            raise HandDriverError(f"refusing to write code {code} outside {lo}..{hi}")
        self._retrying(f.dac, dac.address, f"command write of {f.finger}",
                       lambda: dac.write_code(f.dac_channel, code))

    def _relax_all(self) -> None:
        failures: list[HandDriverError] = []
        codes = []
        for f in self.board.fingers:
            code = self.board.amplifier.code(self.board.relax_command, f.polarity)
            codes.append(code)
            try:
                self._write_code(f, code)
            except HandDriverError as exc:
                failures.append(exc)
        if failures:
            raise HandDriverError(
                f"relax failed on {len(failures)} finger(s): " + "; ".join(map(str, failures))
            )
        self.last_codes = tuple(codes)

    def _read_all(self) -> tuple[float, ...]:
        fingers = self.board.fingers
        per_chip: dict[str, list[FingerChannels]] = {}
        for f in fingers:
            per_chip.setdefault(f.adc, []).append(f)
        volts: dict[str, float] = {}
        for round_index in range(max(len(group) for group in per_chip.values())):
            batch = [group[round_index] for group in per_chip.values()
                     if round_index < len(group)]
            for f in batch:  # start one conversion per chip ...
                adc = self.adcs[f.adc]
                self._retrying(f.adc, adc.address, f"conversion start of {f.finger}",
                               lambda adc=adc, f=f: adc.start_single_shot(f.adc_channel))
            self._sleep(max(self.adcs[f.adc].conversion_time_s for f in batch))
            for f in batch:  # ... then collect them all
                volts[f.finger] = self._collect(f)
        self.last_sensor_v = tuple(volts[f.finger] for f in fingers)
        return tuple(f.calibration.to_position(volts[f.finger]) for f in fingers)

    def _collect(self, f: FingerChannels) -> float:
        """Collect ``f``'s started conversion; a retry converts afresh."""
        adc = self.adcs[f.adc]
        attempts = 0

        def convert() -> float:
            nonlocal attempts
            attempts += 1
            if attempts == 1:
                v = adc.collect_v()
            else:
                v = adc.read_single_ended_v(f.adc_channel)
            if not f.calibration.is_plausible(v):
                lo, hi = f.calibration.sensor_range_v
                raise _ImplausibleReadingError(
                    f"{f.finger}'s sensor reads {v:.3f} V, outside its calibrated "
                    f"{lo:.3f}..{hi:.3f} V +- {f.calibration.plausibility_margin_v} V"
                )
            return v

        return self._retrying(f.adc, adc.address, f"position read of {f.finger}", convert)
