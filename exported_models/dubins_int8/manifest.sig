{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "37f0002be74a5eb987f69213040dd1d4c54284c57f4f55e488d883663e407081",
  "key_id": "287ea0ee70e4b1e8",
  "signature": "xuMi+evy3MDdKFbeKBlPHI7tPSrizw35xYu5ZQYRIPvmkmETWixod/1UgwCqVBf5dcURsrzFVJJM0mWYZ8PVBg=="
}
