"""Register-level driver of the TI ADS1115 16-bit delta-sigma ADC (4 inputs, I2C).

Datasheet: TI SBAS444 "ADS111x Ultra-Small, Low-Power, I2C-Compatible, 860-SPS, 16-Bit
ADCs", section 8.6 Register Map. The addresses, registers and the single-shot read this
driver implements are listed in :class:`Ads1115`.

The analog inputs must stay within GND - 0.3 V .. VDD + 0.3 V whatever the PGA range:
FSR 6.144 V does not let a 3.3 V-supplied chip measure 6 V (docs/hand.md#wiring-the-boards).

A conversion that never completes (OS stuck at 0 after ``poll_limit`` polls) is raised
as ``OSError(errno.ETIMEDOUT)``, the same as a stuck bus, so the board layer retries it
within the same budget.
"""

from __future__ import annotations

import errno
import time
from collections.abc import Callable

from hand_driver.errors import HandDriverError
from hand_driver.i2c_bus import SMBusLike

ADDRESSES = (0x48, 0x49, 0x4A, 0x4B)

REG_CONVERSION = 0x00
REG_CONFIG = 0x01
REG_LO_THRESH = 0x02
REG_HI_THRESH = 0x03

CONFIG_RESET = 0x8583
OS_BIT = 1 << 15
MODE_SINGLE_SHOT = 1 << 8
COMPARATOR_DISABLED = 0b00011  # COMP_MODE 0, COMP_POL 0, COMP_LAT 0, COMP_QUE 11

PGA_FULL_SCALE_V = {0b000: 6.144, 0b001: 4.096, 0b010: 2.048, 0b011: 1.024, 0b100: 0.512,
                    0b101: 0.256}
DATA_RATES_SPS = {0b000: 8, 0b001: 16, 0b010: 32, 0b011: 64, 0b100: 128, 0b101: 250,
                  0b110: 475, 0b111: 860}
MUX_SINGLE_ENDED = {0: 0b100, 1: 0b101, 2: 0b110, 3: 0b111}


def pga_bits(full_scale_v: float) -> int:
    """PGA field for a full-scale range in volts (one of the datasheet's six)."""
    for bits, fsr in PGA_FULL_SCALE_V.items():
        if abs(fsr - full_scale_v) < 1e-9:
            return bits
    raise HandDriverError(
        f"ADS1115 full-scale range {full_scale_v} V is not one of "
        f"{sorted(PGA_FULL_SCALE_V.values())}"
    )


def data_rate_bits(data_rate_sps: int) -> int:
    """DR field for a data rate in samples per second."""
    for bits, sps in DATA_RATES_SPS.items():
        if sps == data_rate_sps:
            return bits
    raise HandDriverError(
        f"ADS1115 data rate {data_rate_sps} SPS is not one of {sorted(DATA_RATES_SPS.values())}"
    )


def single_shot_config(channel: int, full_scale_v: float, data_rate_sps: int) -> int:
    """Config word that starts one single-ended conversion of ``channel`` (AINx vs GND)."""
    if channel not in MUX_SINGLE_ENDED:
        raise HandDriverError(f"ADS1115 channel {channel} does not exist; use 0..3")
    return (
        OS_BIT
        | MUX_SINGLE_ENDED[channel] << 12
        | pga_bits(full_scale_v) << 9
        | MODE_SINGLE_SHOT
        | data_rate_bits(data_rate_sps) << 5
        | COMPARATOR_DISABLED
    )


def code_to_volts(code: int, full_scale_v: float) -> float:
    """Volts for a signed 16-bit conversion result."""
    return code * full_scale_v / 32768.0


class Ads1115:
    """One ADS1115 on a bus. Methods raise ``OSError`` from the bus unchanged.

    Addresses (ADDR pin): 0x48 GND, 0x49 VDD, 0x4A SDA, 0x4B SCL.

    Address pointer register selects one of four 16-bit registers, all big-endian
    (most significant byte first on the wire):

    - 0x00 Conversion (read only): two's complement result, ``code = V / FSR * 32768``,
      clipped to 0x8000..0x7FFF.
    - 0x01 Config (read/write, reset 0x8583):
      bit 15 OS (write 1: start a single-shot conversion; read 0: converting, 1: idle),
      bits 14:12 MUX (100..111 = AINx against GND, single-ended; 000..011 differential),
      bits 11:9 PGA full-scale range (000 6.144 V, 001 4.096 V, 010 2.048 V, 011 1.024 V,
      100 0.512 V, 101..111 0.256 V), bit 8 MODE (1 single-shot / power-down),
      bits 7:5 DR (8, 16, 32, 64, 128, 250, 475, 860 SPS), bits 4:0 comparator
      (COMP_MODE, COMP_POL, COMP_LAT, COMP_QUE; QUE = 11 disables it; ALERT/RDY unused).
    - 0x02 Lo_thresh, 0x03 Hi_thresh: comparator thresholds (not used here).

    A single-ended read is: write Config with OS=1, MUX=1xx, MODE=1 (one
    ``write_i2c_block_data(addr, 0x01, [msb, lsb])``); wait one conversion time (1 / DR);
    poll Config until OS reads 1 (``read_i2c_block_data(addr, 0x01, 2)``); read
    Conversion (``read_i2c_block_data(addr, 0x00, 2)``).
    """

    def __init__(
        self,
        bus: SMBusLike,
        address: int,
        full_scale_v: float = 4.096,
        data_rate_sps: int = 860,
        poll_limit: int = 20,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if address not in ADDRESSES:
            raise HandDriverError(
                f"ADS1115 address 0x{address:02x} is impossible; the ADDR pin selects one of "
                + ", ".join(f"0x{a:02x}" for a in ADDRESSES)
            )
        pga_bits(full_scale_v)
        data_rate_bits(data_rate_sps)
        if poll_limit < 1:
            raise HandDriverError("ADS1115 poll_limit must be >= 1")
        self.bus = bus
        self.address = address
        self.full_scale_v = full_scale_v
        self.data_rate_sps = data_rate_sps
        self.poll_limit = poll_limit
        self._sleep = sleep

    @property
    def conversion_time_s(self) -> float:
        """Nominal time of one conversion (1 / data rate)."""
        return 1.0 / self.data_rate_sps

    def write_register(self, register: int, value: int) -> None:
        """Write a 16-bit register, most significant byte first."""
        self.bus.write_i2c_block_data(self.address, register, [(value >> 8) & 0xFF, value & 0xFF])

    def read_register(self, register: int) -> int:
        """Read a 16-bit register (unsigned)."""
        msb, lsb = self.bus.read_i2c_block_data(self.address, register, 2)
        return (msb << 8) | lsb

    def start_single_shot(self, channel: int) -> None:
        """Start one single-ended conversion of ``channel``."""
        config = single_shot_config(channel, self.full_scale_v, self.data_rate_sps)
        self.write_register(REG_CONFIG, config)

    def conversion_ready(self) -> bool:
        """Whether the OS bit says the device is idle (the last conversion is done)."""
        return bool(self.read_register(REG_CONFIG) & OS_BIT)

    def read_conversion_code(self) -> int:
        """Signed 16-bit content of the Conversion register."""
        raw = self.read_register(REG_CONVERSION)
        return raw - 0x10000 if raw & 0x8000 else raw

    def read_single_ended_v(self, channel: int) -> float:
        """Convert ``channel`` once and return its voltage against GND."""
        self.start_single_shot(channel)
        self._sleep(self.conversion_time_s)
        return self.collect_v()

    def collect_v(self) -> float:
        """Poll OS until the conversion started earlier is done; return its voltage.

        Split from ``read_single_ended_v`` so a caller can start conversions on several
        chips, wait once, then collect them all.
        """
        for _ in range(self.poll_limit):
            if self.conversion_ready():
                return code_to_volts(self.read_conversion_code(), self.full_scale_v)
            self._sleep(self.conversion_time_s / 10.0)
        raise OSError(
            errno.ETIMEDOUT,
            f"ADS1115 at 0x{self.address:02x} did not finish a conversion after "
            f"{self.poll_limit} polls",
        )
