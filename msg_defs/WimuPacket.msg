# One raw WIMU radio packet as the driver received it (for bags and replays).
# The payload bytes are kept as received so any layout can decode them again;
# the decoded counts follow the packet's layout (config/layouts/*.yaml).
# Multi-sample packets (samples_per_packet > 1) carry all samples in payload;
# the count fields then hold sample 0 only.

std_msgs/Header header        # stamp: host receive time; frame_id: sensor name

uint16 node_id                # AM source address
uint16 dest                   # AM destination address
uint8 group                   # AM group
uint8 am_type                 # 0x80 accel+mag, 0x81 accel+mag+gyro (default layout)
uint16 packet_number          # wraps at 65536
int8 rssi                     # dBm as written by the base station; -128 = unknown
uint8 samples_per_packet

uint8[] payload               # the AM payload, byte for byte

# decoded counts of sample 0, chip axes (ADC counts); has_* false when absent
bool has_mag
bool has_gyro
float64[3] accel_counts
float64[3] mag_counts
float64[3] gyro_counts
