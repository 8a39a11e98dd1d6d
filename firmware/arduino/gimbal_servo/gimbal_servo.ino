/*
 * gimbal_servo.ino - Arduino IDE sketch of the gimbal_vbac servo firmware (Arduino Micro,
 * ATmega32U4). Open this folder in the Arduino IDE, select Tools > Board > "Arduino Micro",
 * then Verify / Upload.
 *
 * The code lives in the other files of this sketch folder, which the IDE shows as tabs and
 * compiles with the sketch:
 *   gimbal_fw.cpp   the AVR main: setup() and loop(), Timer1 servo PWM on D9/D10/D11, the
 *                   period interrupt, USB CDC through Serial, watchdog, EEPROM, status LED
 *   fw_core.c/.h    the protocol and servo state core, plain C with no Arduino headers (the
 *                   same files run in the host tests; PROTOCOL.md one folder up is normative)
 *
 * They are kept as .cpp/.c rather than in this .ino so that the IDE compiles them exactly as
 * the headless build does (`make -C firmware/arduino`, see ../README.md): no sketch
 * preprocessing, no generated prototypes. No libraries are needed (no Servo library).
 */
