{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "6aaa781636ed6e9d40661f6e79815b17d81b5e22623b55a95df04850219a68db",
  "key_id": "ff91e6ed2f0be265",
  "signature": "ZHlSyc3II5mXIa+1lswwMjEPdKVroDI/v1Pcg22gc0jEo3tN0du0GF4Mve6aWErCynELilGlRCIM1+HN8BvoCA=="
}
