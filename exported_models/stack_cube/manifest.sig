{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "51a0768a9193171a180af614a27ca1e197a870326b8f7ea0adfd942de40808c1",
  "key_id": "ff91e6ed2f0be265",
  "signature": "y3MLkJTy9+sz3kzE7fvJp2Kp9vpdpFdlKvXAFug5xZC+MxOp/OLsstifu19p8IRoj94SQ9RT3BimagiRQBV4Cg=="
}
