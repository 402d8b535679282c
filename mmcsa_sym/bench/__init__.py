"""The test bench: generated clouds with exact geometry, metrics, the paper reproduction."""
