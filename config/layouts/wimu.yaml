# Default WIMU radio packet (INTERFACE.md "Default WIMU radio packet").
# Node id = AM source address. All fields big-endian (TinyOS nx_ types).
byte_order: big
types:
  0x80:
    name: wimu_accel_mag
    fields:
      - {name: packet_number, type: uint16}          # wraps at 65536
      - {name: rssi, type: int8, unknown: -128}      # dBm, written by the base station
      - {name: accel, type: uint16, count: 3}        # 12-bit ADC counts
      - {name: mag, type: int16, count: 3}           # HMC5843 counts
  0x81:
    name: wimu_accel_mag_gyro
    fields:
      - {name: packet_number, type: uint16}
      - {name: rssi, type: int8, unknown: -128}
      - {name: accel, type: uint16, count: 3}
      - {name: mag, type: int16, count: 3}
      - {name: gyro, type: uint16, count: 3}         # ADC counts
