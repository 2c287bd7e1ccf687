# Shimmer2r SimpleAccelGyro (tinyos-shimmer apps/SimpleAccelGyro): a big-endian
# nx_uint16 counter, then the DMA copy of 7 ADC sample blocks, each 7
# little-endian uint16 channels: accel x, y, z, gyro x, y, z, battery (AnEx 7).
# 100-byte payload; one packet per 7 samples (20 Hz sampling -> ~2.86 packets/s).
# No RSSI field. The AM type is the firmware's choice: 0x7F here; change the key to
# match your build.
types:
  0x7F:
    name: shimmer_simple_accel_gyro
    fields:
      - {name: packet_number, type: uint16, byte_order: big}
    samples:
      count: 7
      fields:
        - {name: accel, type: uint16, count: 3, byte_order: little}
        - {name: gyro, type: uint16, count: 3, byte_order: little}
        - {name: battery, type: uint16, byte_order: little, scale: 0.0014652014652014652}  # volts: 6/4095
