{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "0ad22397b5978739e48c625bbf22f0ae87b95828b6167415a09dfc1b13ef0438",
  "key_id": "2a765bda3671f2a9",
  "signature": "x2G0U3KGxnBeUg8tdQLRQoNvJwaWI3dPL+DBh1LQsOrh24kDKnbMkstZkJzvVk6c1UFCqfH90Juq24bgy/5AAA=="
}
