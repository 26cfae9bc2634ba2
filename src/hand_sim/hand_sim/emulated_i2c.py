"""Emulated hand boards: an object that quacks like ``smbus2.SMBus``, hosting register-level
models of the chips hand_driver supports, wired to a ``FirstOrderHand``.

So hand_driver's ``i2c`` backend runs end to end without hardware: its drivers write the
same bytes they would write to the real boards, and read back what the real chips would
answer for the simulated finger positions. ``EmulatedAd5696r`` and ``EmulatedAds1115``
model the chips (register maps as in their datasheets; see ``hand_driver.ads1115`` and
``hand_driver.ad5696r`` for the frames; what each models is in its class docstring).
``EmulatedSMBus`` offers the transfers the drivers use, logs them for the tests and
injects bus faults; ``EmulatedHandRig`` wires the chips to the plant.

Time: nothing here reads a clock. ``EmulatedHandRig.advance(dt_s)`` holds the DAC
outputs for ``dt_s`` and steps the plant, so closed-loop tests are deterministic; a node
that wants real time calls ``advance`` with the measured period of its timer.
See docs/hand.md.
"""

from __future__ import annotations

import errno
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

from node_common.hand_graph import FINGER_NAMES

from hand_sim.errors import HandSimError
from hand_sim.plant import FirstOrderHand

SMBUS_BLOCK_MAX = 32


class EmulatedChip(Protocol):
    """What ``EmulatedSMBus`` needs from a chip model."""

    address: int

    def write_block(self, register: int, data: Sequence[int]) -> None:
        """Receive the bytes after the address byte of a write."""

    def read_block(self, register: int, length: int) -> list[int]:
        """Receive ``register`` in a write, then answer ``length`` bytes after a repeated start."""


@dataclass(frozen=True)
class I2cTransfer:
    """One transfer as the bus saw it; ``error`` is the errno it failed with, if any."""

    kind: str  # "write" or "read"
    address: int
    register: int
    data: tuple[int, ...]
    error: int | None = None

    def wire_bytes(self) -> tuple[int, ...]:
        """The bytes on SDA, address bytes included (R/W bit in bit 0)."""
        write_address = self.address << 1
        if self.kind == "write":
            return (write_address, self.register, *self.data)
        return (write_address, self.register, write_address | 1, *self.data)


@dataclass
class _Fault:
    errno_code: int
    address: int | None
    remaining: int | None

    def matches(self, address: int) -> bool:
        return (self.address is None or self.address == address) and self.remaining != 0


class EmulatedSMBus:
    """Stands in for ``smbus2.SMBus(bus_number)`` with emulated chips attached.

    Offers exactly the transfers the drivers use (``write_i2c_block_data``,
    ``read_i2c_block_data``) plus ``close()`` and the context manager, and keeps a log of
    every transfer (``transfers``) so tests can compare the bytes with the datasheet
    frames.

    Faults: ``inject_nack(address)`` answers transfers to that address with
    ``OSError(errno.EREMOTEIO)`` (121, what smbus2 raises on a NACK);
    ``inject_timeout(address=None)`` raises ``OSError(errno.ETIMEDOUT)`` (110; the whole
    bus when ``address`` is None); both for ``transfers`` transfers or until
    ``clear_faults()``.
    """

    def __init__(self, bus_number: int = 1) -> None:
        self.bus_number = bus_number
        self.chips: dict[int, EmulatedChip] = {}
        self.transfers: list[I2cTransfer] = []
        self._faults: list[_Fault] = []
        self._open = True

    def attach(self, chip: EmulatedChip) -> None:
        """Put a chip on the bus at its address."""
        if chip.address in self.chips:
            raise HandSimError(
                f"two emulated chips at address 0x{chip.address:02x}; give each its own address"
            )
        self.chips[chip.address] = chip

    # --- fault injection -------------------------------------------------------------
    def inject_nack(self, address: int, transfers: int | None = None) -> None:
        """The chip at ``address`` stops acknowledging (``transfers`` times, or until cleared)."""
        self._faults.append(_Fault(errno.EREMOTEIO, address, transfers))

    def inject_timeout(self, address: int | None = None, transfers: int | None = None) -> None:
        """Transfers (to ``address``, or any) time out, as when SDA or SCL is held low."""
        self._faults.append(_Fault(errno.ETIMEDOUT, address, transfers))

    def clear_faults(self) -> None:
        """Remove every injected bus fault."""
        self._faults.clear()

    def clear_log(self) -> None:
        """Forget the transfers logged so far."""
        self.transfers.clear()

    # --- smbus2.SMBus surface ----------------------------------------------------------
    def write_i2c_block_data(
        self, i2c_addr: int, register: int, data: Sequence[int], force: bool | None = None
    ) -> None:
        """Like smbus2: START, addr+W, ``register``, ``data``..., STOP."""
        payload = _bytes_checked(data)
        self._check_register(register)
        self._begin("write", i2c_addr, register, payload)
        self.chips[i2c_addr].write_block(register, payload)
        self.transfers.append(I2cTransfer("write", i2c_addr, register, payload))

    def read_i2c_block_data(
        self, i2c_addr: int, register: int, length: int, force: bool | None = None
    ) -> list[int]:
        """Like smbus2: START, addr+W, ``register``, Sr, addr+R, ``length`` bytes, STOP."""
        if not 0 < length <= SMBUS_BLOCK_MAX:
            raise ValueError(f"Desired block length over {SMBUS_BLOCK_MAX} bytes")
        self._check_register(register)
        self._begin("read", i2c_addr, register, ())
        answer = [b & 0xFF for b in self.chips[i2c_addr].read_block(register, length)]
        self.transfers.append(I2cTransfer("read", i2c_addr, register, tuple(answer)))
        return answer

    def close(self) -> None:
        """Release the (emulated) bus; later transfers fail like on a closed file."""
        self._open = False

    def __enter__(self) -> EmulatedSMBus:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # --- internals ---------------------------------------------------------------------
    @staticmethod
    def _check_register(register: int) -> None:
        if not 0 <= register <= 0xFF:
            raise ValueError(f"register {register} does not fit in a byte")

    def _begin(self, kind: str, address: int, register: int, payload: tuple[int, ...]) -> None:
        if not self._open:
            raise OSError(errno.EBADF, os.strerror(errno.EBADF))
        for fault in self._faults:
            if fault.matches(address):
                if fault.remaining is not None:
                    fault.remaining -= 1
                self._fail(kind, address, register, payload, fault.errno_code)
        if address not in self.chips:
            self._fail(kind, address, register, payload, errno.EREMOTEIO)

    def _fail(
        self, kind: str, address: int, register: int, payload: tuple[int, ...], code: int
    ) -> None:
        self.transfers.append(I2cTransfer(kind, address, register, payload, code))
        raise OSError(code, os.strerror(code))


def _bytes_checked(data: Sequence[int]) -> tuple[int, ...]:
    values = tuple(int(b) for b in data)
    if len(values) > SMBUS_BLOCK_MAX:
        raise ValueError(f"Data length cannot exceed {SMBUS_BLOCK_MAX} bytes")
    if any(not 0 <= b <= 0xFF for b in values):
        raise ValueError(f"I2C data bytes must be 0..255, got {values}")
    return values


# ------------------------------------------------------------------------------------
# AD5696R
# ------------------------------------------------------------------------------------
AD5696R_ADDRESSES = (0x0C, 0x0D, 0x0E, 0x0F)
_AD5696R_INTERNAL_VREF_V = 2.5


class EmulatedAd5696r:
    """AD5696R quad 16-bit DAC.

    Input and DAC registers per channel, commands 0x0..0x7 (write input, update,
    write-and-update, power-down, LDAC mask, software reset, internal reference),
    readback of input registers with auto-increment (wrapping from D to A), RSTSEL
    (power-on / reset code zero or mid-scale), the LDAC pin held high (command 0x1 does
    not reach the output unless ``ldac_pin_low``). Reserved commands 0x8..0xF are
    ignored. Output ``Vref * gain * code / 65536``; a powered-down channel outputs 0 V,
    and with the internal reference off the output is built from ``external_vref_v``
    (0 V unless given).
    """

    def __init__(
        self,
        address: int = 0x0C,
        gain: int = 1,
        reset_to_midscale: bool = True,
        ldac_pin_low: bool = False,
        external_vref_v: float = 0.0,
    ) -> None:
        if address not in AD5696R_ADDRESSES:
            raise HandSimError(f"AD5696R cannot sit at 0x{address:02x}; use 0x0C..0x0F")
        if gain not in (1, 2):
            raise HandSimError("AD5696R gain is 1 or 2 (GAIN pin)")
        self.address = address
        self.gain = gain
        self.reset_to_midscale = reset_to_midscale
        self.ldac_pin_low = ldac_pin_low
        self.external_vref_v = external_vref_v
        self.power_on_reset()

    def power_on_reset(self) -> None:
        """State after power-up or command 0x6: codes at zero or mid-scale per RSTSEL."""
        code = 0x8000 if self.reset_to_midscale else 0x0000
        self.input_codes = [code] * 4
        self.dac_codes = [code] * 4
        self.power_down_modes = [0] * 4
        self.ldac_mask = 0
        self.internal_reference_on = True

    @staticmethod
    def _selected(address_bits: int) -> list[int]:
        return [ch for ch in range(4) if address_bits >> ch & 1]

    def write_block(self, register: int, data: Sequence[int]) -> None:
        """Command byte in ``register``, 16-bit data word in ``data`` (MSB first)."""
        if len(data) != 2:
            return  # the 24-bit shift register never completes: no command executes
        command, address_bits = register >> 4, register & 0xF
        word = data[0] << 8 | data[1]
        channels = self._selected(address_bits)
        if command == 0x1:
            for ch in channels:
                self.input_codes[ch] = word
                if self.ldac_pin_low and not self.ldac_mask >> ch & 1:
                    self.dac_codes[ch] = word
        elif command == 0x2:
            for ch in channels:
                self.dac_codes[ch] = self.input_codes[ch]
        elif command == 0x3:
            for ch in channels:
                self.input_codes[ch] = word
                self.dac_codes[ch] = word
        elif command == 0x4:
            self.power_down_modes = [word >> (2 * ch) & 0b11 for ch in range(4)]
        elif command == 0x5:
            self.ldac_mask = word & 0xF
        elif command == 0x6:
            self.power_on_reset()
        elif command == 0x7:
            self.internal_reference_on = not word & 1

    def read_block(self, register: int, length: int) -> list[int]:
        """Input registers from the selected channel on, auto-incrementing, MSB first."""
        channels = self._selected(register & 0xF)
        start = channels[0] if len(channels) == 1 else 0
        out: list[int] = []
        channel = start
        while len(out) < length:
            code = self.input_codes[channel]
            out += [code >> 8, code & 0xFF]
            channel = (channel + 1) % 4
        return out[:length]

    def output_v(self, channel: int) -> float:
        """Voltage at VOUTx."""
        if self.power_down_modes[channel]:
            return 0.0
        vref = _AD5696R_INTERNAL_VREF_V if self.internal_reference_on else self.external_vref_v
        return vref * self.gain * self.dac_codes[channel] / 65536.0


# ------------------------------------------------------------------------------------
# ADS1115
# ------------------------------------------------------------------------------------
ADS1115_ADDRESSES = (0x48, 0x49, 0x4A, 0x4B)
_ADS1115_FSR_V = (6.144, 4.096, 2.048, 1.024, 0.512, 0.256, 0.256, 0.256)
# MUX field -> (positive input, negative input or None for GND)
_ADS1115_MUX = {0: (0, 1), 1: (0, 3), 2: (1, 3), 3: (2, 3), 4: (0, None), 5: (1, None),
                6: (2, None), 7: (3, None)}


class EmulatedAds1115:
    """ADS1115 16-bit ADC.

    Pointer, Conversion, Config (reset 0x8583), Lo/Hi thresholds; single-shot
    conversions that sample the input when started and complete after ``busy_polls``
    reads of Config with OS = 0 (deterministic, instead of a wall-clock conversion time;
    OS = 1 written mid-conversion is ignored, as on the chip); continuous mode samples on
    each Conversion read; all MUX (single-ended and differential) and PGA settings. The
    comparator and ALERT/RDY pin are not modelled. Reads of more than two bytes return
    0xFF after the register (the chip stops driving SDA; assumed).

    Faults: ``stick_conversion(code)`` freezes the Conversion register (a stuck
    converter) and ``stall_conversions()`` keeps OS at 0 (a conversion that never ends).
    """

    def __init__(
        self,
        address: int = 0x48,
        read_input_v: Callable[[int], float] | None = None,
        busy_polls: int = 1,
    ) -> None:
        if address not in ADS1115_ADDRESSES:
            raise HandSimError(f"ADS1115 cannot sit at 0x{address:02x}; use 0x48..0x4B")
        if busy_polls < 0:
            raise HandSimError("busy_polls must be >= 0")
        self.address = address
        self.read_input_v = read_input_v or (lambda channel: 0.0)
        self.busy_polls = busy_polls
        self.pointer = 0
        self.conversion = 0
        self.config = 0x8583 & 0x7FFF  # reset value; OS is composed on read
        self.lo_thresh = 0x8000
        self.hi_thresh = 0x7FFF
        self._busy_left = 0
        self._pending: int | None = None
        self.stuck_code: int | None = None
        self.stalled = False
        self.conversions_started = 0

    # --- faults ------------------------------------------------------------------------
    def stick_conversion(self, code: int) -> None:
        """Freeze the Conversion register at ``code`` (signed 16-bit)."""
        if not -0x8000 <= code <= 0x7FFF:
            raise HandSimError(f"stuck code {code} is outside the signed 16-bit range")
        self.stuck_code = code

    def stall_conversions(self, stalled: bool = True) -> None:
        """Conversions never finish: OS reads 0 for ever."""
        self.stalled = stalled

    def clear_faults(self) -> None:
        """Undo ``stick_conversion`` and ``stall_conversions``."""
        self.stuck_code = None
        self.stalled = False

    # --- conversion model --------------------------------------------------------------
    @property
    def full_scale_v(self) -> float:
        """Full-scale range selected by the PGA field."""
        return _ADS1115_FSR_V[self.config >> 9 & 0b111]

    def _sample_code(self) -> int:
        positive, negative = _ADS1115_MUX[self.config >> 12 & 0b111]
        volts = self.read_input_v(positive) - (0.0 if negative is None else
                                               self.read_input_v(negative))
        code = round(volts / self.full_scale_v * 32768.0)
        return max(-0x8000, min(0x7FFF, code))

    @property
    def _continuous(self) -> bool:
        return not self.config >> 8 & 1

    def _finish_if_done(self) -> None:
        if not self.stalled and self._busy_left == 0 and self._pending is not None:
            self.conversion, self._pending = self._pending, None

    def _conversion_value(self) -> int:
        self._finish_if_done()
        if self.stuck_code is not None:
            return self.stuck_code
        if self._continuous:
            self.conversion = self._sample_code()
        return self.conversion

    def _config_value(self) -> int:
        busy = self.stalled or self._continuous
        if not busy and self._busy_left > 0:
            self._busy_left -= 1
            busy = True
        self._finish_if_done()
        return (self.config & 0x7FFF) | (0 if busy else 0x8000)

    # --- bus side ----------------------------------------------------------------------
    def write_block(self, register: int, data: Sequence[int]) -> None:
        """Pointer byte in ``register``; a 16-bit register value in ``data`` if present."""
        self.pointer = register & 0b11
        if len(data) < 2:
            return
        value = data[0] << 8 | data[1]
        if self.pointer == 0x01:
            self._finish_if_done()
            converting = self.stalled or self._busy_left > 0
            self.config = value & 0x7FFF  # OS is an action on write, a status on read
            # OS = 1 starts a conversion only from the power-down state (not mid-conversion).
            if value & 0x8000 and not self._continuous and not converting:
                self.conversions_started += 1
                self._pending = self._sample_code()
                self._busy_left = self.busy_polls
                self._finish_if_done()
        elif self.pointer == 0x02:
            self.lo_thresh = value
        elif self.pointer == 0x03:
            self.hi_thresh = value
        # 0x00 (Conversion) is read only: the write is ignored.

    def read_block(self, register: int, length: int) -> list[int]:
        """Set the pointer to ``register`` and read it, MSB first."""
        self.pointer = register & 0b11
        if self.pointer == 0x00:
            value = self._conversion_value() & 0xFFFF
        elif self.pointer == 0x01:
            value = self._config_value()
        elif self.pointer == 0x02:
            value = self.lo_thresh
        else:
            value = self.hi_thresh
        return ([value >> 8, value & 0xFF] + [0xFF] * length)[:length]


# ------------------------------------------------------------------------------------
# The hand rig: chips wired to the plant
# ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FingerWiring:
    """How one finger is wired: DAC channel -> amplifier -> motor; sensor -> ADC channel.

    Amplifier: ``u = polarity * (Vdac - amplifier_zero_v) / amplifier_v_per_unit``,
    clipped to [-1, 1] (the amplifier's rails). Sensor: linear from ``sensor_open_v``
    (position 0) to ``sensor_closed_v`` (position 1), through a unity-gain buffer.
    """

    dac_address: int
    dac_channel: int
    adc_address: int
    adc_channel: int
    sensor_open_v: float
    sensor_closed_v: float
    polarity: int = 1
    amplifier_zero_v: float = 1.25
    amplifier_v_per_unit: float = 1.25

    def __post_init__(self) -> None:
        if self.dac_channel not in range(4) or self.adc_channel not in range(4):
            raise HandSimError("DAC and ADC channels are 0..3 (A..D, AIN0..AIN3)")
        if self.polarity not in (1, -1):
            raise HandSimError("polarity is 1 or -1")
        if self.amplifier_v_per_unit <= 0.0:
            raise HandSimError("amplifier_v_per_unit must be > 0")


DEFAULT_WIRING: tuple[FingerWiring, ...] = (
    FingerWiring(0x0C, 0, 0x48, 0, sensor_open_v=0.45, sensor_closed_v=2.85),
    FingerWiring(0x0C, 1, 0x48, 1, sensor_open_v=0.40, sensor_closed_v=2.95),
    FingerWiring(0x0C, 2, 0x48, 2, sensor_open_v=0.42, sensor_closed_v=2.90),
    FingerWiring(0x0C, 3, 0x48, 3, sensor_open_v=0.38, sensor_closed_v=2.92),
    FingerWiring(0x0D, 0, 0x49, 0, sensor_open_v=2.90, sensor_closed_v=0.41, polarity=-1),
)
"""Thumb..pinky as in hand_driver's ``config/board_example.yaml`` (a test keeps them equal):
four fingers on the first DAC/ADC pair, the pinky on the second, its sensor mounted the
other way round and its motor leads swapped."""


class EmulatedHandRig:
    """A ``FirstOrderHand`` behind emulated AD5696R and ADS1115 chips on an ``EmulatedSMBus``."""

    def __init__(
        self,
        wiring: Sequence[FingerWiring] = DEFAULT_WIRING,
        plant: FirstOrderHand | None = None,
        bus_number: int = 1,
        dac_gain: int = 1,
        adc_busy_polls: int = 1,
    ) -> None:
        if len(wiring) != len(FINGER_NAMES):
            raise HandSimError(f"need wiring for 5 fingers, got {len(wiring)}")
        taken_dac = {(w.dac_address, w.dac_channel) for w in wiring}
        taken_adc = {(w.adc_address, w.adc_channel) for w in wiring}
        if len(taken_dac) != 5 or len(taken_adc) != 5:
            raise HandSimError("two fingers share a DAC or ADC channel in the rig wiring")
        self.wiring = tuple(wiring)
        self.plant = plant if plant is not None else FirstOrderHand()
        self.bus = EmulatedSMBus(bus_number)
        self.dacs: dict[int, EmulatedAd5696r] = {}
        self.adcs: dict[int, EmulatedAds1115] = {}
        for w in self.wiring:
            if w.dac_address not in self.dacs:
                self.dacs[w.dac_address] = EmulatedAd5696r(w.dac_address, gain=dac_gain)
                self.bus.attach(self.dacs[w.dac_address])
            if w.adc_address not in self.adcs:
                self.adcs[w.adc_address] = EmulatedAds1115(
                    w.adc_address, self._input_reader(w.adc_address), adc_busy_polls
                )
                self.bus.attach(self.adcs[w.adc_address])

    def _input_reader(self, adc_address: int) -> Callable[[int], float]:
        def read(channel: int) -> float:
            for index, w in enumerate(self.wiring):
                if w.adc_address == adc_address and w.adc_channel == channel:
                    return self.sensor_v(index)
            return 0.0  # unconnected input pulled to GND

        return read

    def sensor_v(self, finger_index: int) -> float:
        """What finger ``finger_index``'s sensor puts on its ADC input now."""
        w = self.wiring[finger_index]
        x = self.plant.fingers[finger_index].measure()
        return w.sensor_open_v + x * (w.sensor_closed_v - w.sensor_open_v)

    def commands(self) -> tuple[float, ...]:
        """Actuator commands the amplifiers make of the present DAC outputs."""
        out = []
        for w in self.wiring:
            volts = self.dacs[w.dac_address].output_v(w.dac_channel)
            u = w.polarity * (volts - w.amplifier_zero_v) / w.amplifier_v_per_unit
            out.append(max(-1.0, min(1.0, u)))
        return tuple(out)

    def advance(self, dt_s: float) -> tuple[float, ...]:
        """Hold the present DAC outputs for ``dt_s`` seconds; return the true positions."""
        return self.plant.step(self.commands(), dt_s)
