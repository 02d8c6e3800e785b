{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "7d6fec05e93937754a73cde769d1d9d08445f2f4be27b1bb53f680bad5cfe853",
  "key_id": "ff91e6ed2f0be265",
  "signature": "/XFsY2Bqgx6ugWiyrHBamyc+WKZN+49dVYRq6JSs54MHvNNIVpq1Fyfs6nYF/B1ixO3spkm8niK8w8+E4JdoCQ=="
}
