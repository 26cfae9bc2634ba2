"""Register-level driver of the Analog Devices AD5696R quad 16-bit nanoDAC+ (I2C).

Datasheet: Analog Devices "AD5696R/AD5695R/AD5694R Quad 16-/14-/12-Bit nanoDAC+ with
2 ppm/C Reference, I2C Interface", Rev. B ("Serial Interface", "Write Operation",
"Read Operation", "Power-Down Operation", "LDAC Mask Register" sections). The address,
frames and commands this driver implements are listed in :class:`Ad5696r`.

Output: ``Vout = Vref * gain * code / 65536`` with the internal 2.5 V reference and the
GAIN pin giving x1 or x2. Hand boards must tie RSTSEL high so the outputs power up at
mid-scale, which a bipolar amplifier centred there maps to "no drive". Never use the
power-down command on such a board: a powered-down output sits at 0 V, which that
amplifier turns into full reverse drive. See docs/hand.md#wiring-the-boards.
"""

from __future__ import annotations

from hand_driver.errors import HandDriverError
from hand_driver.i2c_bus import SMBusLike

ADDRESSES = (0x0C, 0x0D, 0x0E, 0x0F)

CMD_NOP = 0x0
CMD_WRITE_INPUT = 0x1
CMD_UPDATE_DAC = 0x2
CMD_WRITE_AND_UPDATE = 0x3
CMD_POWER = 0x4
CMD_LDAC_MASK = 0x5
CMD_SOFTWARE_RESET = 0x6
CMD_REFERENCE_SETUP = 0x7

CHANNELS = "ABCD"
CHANNEL_BITS = {"A": 0b0001, "B": 0b0010, "C": 0b0100, "D": 0b1000}

CODE_MAX = 0xFFFF
INTERNAL_REFERENCE_V = 2.5


def command_byte(command: int, channel: str) -> int:
    """``C3..C0`` in the high nibble, the channel's address bit in the low nibble."""
    if channel not in CHANNEL_BITS:
        raise HandDriverError(f"AD5696R channel {channel!r} does not exist; use one of A, B, C, D")
    return (command & 0xF) << 4 | CHANNEL_BITS[channel]


class Ad5696r:
    """One AD5696R on a bus. Methods raise ``OSError`` from the bus unchanged.

    Address: ``0b00011 A1 A0``, i.e. 0x0C..0x0F set by the A1/A0 pins.

    Every write is 3 bytes after the address: a command byte, then a 16-bit data word MSB
    first (``write_i2c_block_data(addr, command_byte, [msb, lsb])``). Command byte =
    ``C3..C0 << 4 | DAC D, C, B, A address bits`` (DAC A = 0b0001, B = 0b0010, C = 0b0100,
    D = 0b1000; several bits address several channels at once). Commands (Table 7):

    - 0x0 no operation; 0x1 write input register n (output follows only with LDAC);
      0x2 update DAC register n from input register n;
      0x3 write to and update DAC channel n (independent of LDAC) - what ``write_code`` uses;
    - 0x4 power down/up: data bits DB7..DB0 hold two PD bits per channel (DB1:0 DAC A ..
      DB7:6 DAC D; 00 normal, 01 1 kOhm to GND, 10 100 kOhm to GND, 11 three-state);
    - 0x5 LDAC mask register (DB3..DB0); 0x6 software reset (power-on reset);
    - 0x7 internal reference setup: DB0 = 0 reference on (the power-on default), 1 off.

    Readback: ``read_i2c_block_data(addr, command_byte, 2 * n)``: the command byte selects
    the first channel (the datasheet asks for the no-operation command; if several address
    bits are set, channel A is read), then the chip returns input register n, n + 1, ...
    as 16-bit words, MSB first.
    """

    def __init__(
        self, bus: SMBusLike, address: int, vref_v: float = INTERNAL_REFERENCE_V, gain: int = 1
    ) -> None:
        if address not in ADDRESSES:
            raise HandDriverError(
                f"AD5696R address 0x{address:02x} is impossible; A1/A0 select one of "
                + ", ".join(f"0x{a:02x}" for a in ADDRESSES)
            )
        if gain not in (1, 2):
            raise HandDriverError(f"AD5696R gain {gain} is not what the GAIN pin allows (1 or 2)")
        self.bus = bus
        self.address = address
        self.vref_v = vref_v
        self.gain = gain

    def _write(self, command: int, channel_bits: int, word: int) -> None:
        self.bus.write_i2c_block_data(
            self.address, (command & 0xF) << 4 | channel_bits, [(word >> 8) & 0xFF, word & 0xFF]
        )

    def write_code(self, channel: str, code: int) -> None:
        """Write ``code`` to ``channel`` and update its output at once (command 0x3)."""
        if not 0 <= code <= CODE_MAX:
            raise HandDriverError(f"AD5696R code {code} is outside 0..{CODE_MAX}")
        self._write(CMD_WRITE_AND_UPDATE, CHANNEL_BITS[_channel(channel)], code)

    def read_input_code(self, channel: str) -> int:
        """Read back ``channel``'s input register (no-operation command byte)."""
        msb, lsb = self.bus.read_i2c_block_data(self.address, command_byte(CMD_NOP, channel), 2)
        return (msb << 8) | lsb

    def set_internal_reference(self, enabled: bool) -> None:
        """Switch the internal 2.5 V reference on (DB0 = 0) or off (DB0 = 1)."""
        self._write(CMD_REFERENCE_SETUP, 0b0000, 0 if enabled else 1)

    def power_up_all(self) -> None:
        """Put all four channels in normal operation (PD bits 00)."""
        self._write(CMD_POWER, 0b0000, 0x0000)

    def output_v(self, code: int) -> float:
        """Nominal output voltage for ``code``."""
        return self.vref_v * self.gain * code / 65536.0


def _channel(channel: str) -> str:
    if channel not in CHANNEL_BITS:
        raise HandDriverError(f"AD5696R channel {channel!r} does not exist; use one of A, B, C, D")
    return channel
