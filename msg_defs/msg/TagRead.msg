# TagRead.msg: one reply of one tag, as the reader reported it
builtin_interfaces/Time stamp   # when the reply was received
string epc                      # EPC, upper-case hex, no separators
uint8 antenna                   # reader port, 1-based
float32 rssi                    # dBm
float32 phase                   # radians, in [0, phase_period)
float32 phase_period            # pi for readers with a 180 degree ambiguity, 2*pi otherwise
uint32 frequency                # carrier frequency, kHz
