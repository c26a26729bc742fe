"""Runs the elbow-node firmware at power-up, unless the BOOT button is held (safe mode)."""

import config
import hw

if hw.safe_mode(config.SAFE_MODE_PIN):
    print("atugv elbow node: safe mode (BOOT held), firmware not started")
else:
    import app

    app.main()
