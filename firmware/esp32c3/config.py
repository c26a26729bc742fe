"""Pin map and settings of one elbow node: the only file a lab edits per board.

Copy the whole folder with ``mpremote cp``; set ``NODE_ID`` to the node id of the servo map
(configs/servo_map.toml). Times are in ms, pulse widths in us.
"""

from micropython import const

NODE_ID = const(4)  # node id of this board in the servo map (0..254)
CHANNELS = const(2)  # servo channels: one PWM pin and one potentiometer pin each

# Servo PWM outputs (50 Hz) and potentiometer ADC inputs, channel 0 first. ESP32-C3: ADC1 is
# on GPIO0..GPIO4 (ADC2 is unreliable while Wi-Fi runs; the firmware never starts Wi-Fi).
SERVO_PINS = (6, 7)
POT_PINS = (0, 1)
PWM_FREQ_HZ = const(50)

# Serial line to the gateway: "usb" = the C3's built-in USB-Serial/JTAG (sys.stdin/stdout,
# the REPL's line; Ctrl-C is disabled while the firmware runs), "uart" = UART1 on the pins below.
LINE = "usb"
UART_ID = const(1)
UART_TX_PIN = const(21)
UART_RX_PIN = const(20)
BAUDRATE = const(115200)

LED_PIN = const(8)  # on-board LED of most C3 boards (active low)
LED_ACTIVE_LOW = True
SAFE_MODE_PIN = const(9)  # the BOOT button: held at start-up -> no firmware, REPL stays usable

TICK_MS = const(4)  # control tick: slew, PWM update, watchdog (250 Hz)
STATE_MS = const(20)  # STATE period (50 Hz)
HOST_WATCHDOG_MS = const(500)  # hold when the host is silent this long
HARDWARE_WDT_MS = const(2000)  # machine.WDT: resets the chip if the main loop stalls
