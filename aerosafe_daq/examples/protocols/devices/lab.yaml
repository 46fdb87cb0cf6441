# An example of the real lab. Replace the placeholder ports and addresses with yours:
# `ls -l /dev/serial/by-id/` lists USB serial adapters by a name that survives re-plugging.
name: lab
description: the physical testbed (example; edit the ports and addresses)

sensors:
  # SPS30s on USB-UART adapters (SHDLC at 115200 baud). One entry per testbed sensor.
  pm-00: {driver: sps30-uart, port: /dev/serial/by-id/usb-FTDI_sps30-00-if00-port0}
  pm-01: {driver: sps30-uart, port: /dev/serial/by-id/usb-FTDI_sps30-01-if00-port0}
  pm-02: {driver: sps30-uart, port: /dev/serial/by-id/usb-FTDI_sps30-02-if00-port0}
  pm-10: {driver: sps30-uart, port: /dev/serial/by-id/usb-FTDI_sps30-10-if00-port0}
  pm-11: {driver: sps30-uart, port: /dev/serial/by-id/usb-FTDI_sps30-11-if00-port0}
  pm-12: {driver: sps30-uart, port: /dev/serial/by-id/usb-FTDI_sps30-12-if00-port0}
  pm-20: {driver: sps30-uart, port: /dev/serial/by-id/usb-FTDI_sps30-20-if00-port0}
  pm-21: {driver: sps30-uart, port: /dev/serial/by-id/usb-FTDI_sps30-21-if00-port0}
  # An SPS30 wired to a Raspberry Pi's I2C bus instead:
  pm-22: {driver: sps30-i2c, bus: /dev/i2c-1, address: 0x69}

cougher:
  # The rover runs `aerosafe agent --listen 0.0.0.0:7300` on its Raspberry Pi. The agent takes
  # only requests carrying its token: copy its ~/.config/aerosafe/agent-token (mode 600) to
  # the same path on this host (docs/agent-protocol.md). token_file names the copy (relative
  # to this file, or ~/); the token itself never goes here. AEROSAFE_AGENT_TOKEN_FILE is read
  # when an entry names none. One token file copied to both rovers serves both.
  rover: {driver: rover-agent, address: 192.168.1.21:7300, speed: 0.2 m/s, timeout: 90 s,
          token_file: ~/.config/aerosafe/agent-token}
  # LCUS-2 USB relay board: channel 1 triggers the fog machine, channel 2 the compressor valve.
  fog: {driver: relay-lcus, port: /dev/serial/by-id/usb-1a86_USB_Serial-if00-port0, channel: 1}
  compressor: {driver: relay-lcus, port: /dev/serial/by-id/usb-1a86_USB_Serial-if00-port0, channel: 2}

purifier:
  rover: {driver: rover-agent, address: 192.168.1.22:7300, speed: 0.2 m/s,
          token_file: ~/.config/aerosafe/agent-token}
  # Levoit Core 200S over the VeSync cloud. Credentials come from the environment
  # (VESYNC_EMAIL, VESYNC_PASSWORD) or from credentials_file, never from this file.
  fan: {driver: vesync, model: core-200s, device_name: AeroSafe purifier}

# The portable AC is switched by hand: the engine asks the operator and waits.
ac: {driver: manual}

# ReSpeaker 4-mic array on the central sensing unit.
microphone: {driver: sounddevice, device: ReSpeaker 4 Mic Array, channels: 4, samplerate: 16000}
