"""From drive logs to partial BEV world states: MCAP reading, point decoding, labels, odometry, accumulation,
rasterisation, augmentation and dataset converters. Knows nothing about SQL or HTTP."""
