"""The elbow node's MicroPython firmware and its PC harness, installed as package data
(``atugv_firmware``) so that ``--emulate micropython`` works from an installed wheel too.
Nothing here is imported by CPython code; the files run under MicroPython."""
