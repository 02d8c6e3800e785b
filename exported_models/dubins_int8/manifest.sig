{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "37f0002be74a5eb987f69213040dd1d4c54284c57f4f55e488d883663e407081",
  "key_id": "2a765bda3671f2a9",
  "signature": "3TS7V1C1srON86cAcHI3iBbm4gNqSwH10wZuPj2MDKlfo4JEHK9SDHDOxY0DUZSKgiDvNmYPhv0nBhzRmMuGDw=="
}
