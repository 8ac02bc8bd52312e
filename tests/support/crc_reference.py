"""The one reference CRC of the protocol: CRC-8 SAE J1850 (AUTOSAR E2E profile 1), bit by bit.

Written from the standard's definition, independently of the table-driven codec under test
(``sma_hil.rig.protocol.crc8_sae_j1850``): an 8-bit register preset to 0xFF, the message fed
through it one bit at a time, each byte's most significant bit first (no reflection of the input
or of the result), the generator polynomial x^8 + x^4 + x^3 + x^2 + 1 (0x1D), and the final
register xored with 0xFF. Its check value, the CRC of b"123456789", is 0x4B.

The tests check the codec and every committed test vector against it, so the vectors, the
Python codec and the firmware's C all answer to this one.
"""

POLY = 0x1D
INIT = 0xFF
XOR_OUT = 0xFF


def bitwise_crc8(data: bytes) -> int:
    """CRC-8 SAE J1850 of ``data`` (0..255), one message bit at a time through the register."""
    crc = INIT
    for byte in data:
        for bit in range(7, -1, -1):
            feedback = (crc >> 7) ^ ((byte >> bit) & 1)
            crc = (crc << 1) & 0xFF
            if feedback:
                crc ^= POLY
    return crc ^ XOR_OUT
