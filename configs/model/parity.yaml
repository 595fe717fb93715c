# ACoT-VLA model preset (acot/model/presets.py): the official model at the parity harness's small shape.
preset: parity
