"""Table 2: perishable inventory with a calibrated demand model."""
