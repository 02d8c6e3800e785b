{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "4f0bec8eb9dbd9f0b12bba8a0d338c79e671029b3421a8719713df3112aeade6",
  "key_id": "2a765bda3671f2a9",
  "signature": "rvdUCR8wjlf7csXZJzAjPbCtXTNyGPD35pW/MfW0XZ+IuJjfHzbDdD++G/3f6Vrx8oTms2snBvN45hpsnpWiCA=="
}
