{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "51a0768a9193171a180af614a27ca1e197a870326b8f7ea0adfd942de40808c1",
  "key_id": "8ab435ed14df16e0",
  "signature": "FpTwqEY+5EwhRTmEDJ4X4FHzxHf/m6ZQv63IKLfqDiCF/GASX6AkLwT1u9qo4RIjmsxD3iUpRBK3TNs/+2/qDg=="
}
