"""Measurement and deployment tools: QP bench, loop bench, instruction count, host stalls."""
