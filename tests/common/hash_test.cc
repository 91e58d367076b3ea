// Hash64 must be XXH64 bit for bit: the store keeps these hashes in SQLite,
// so a change of function would make every resent step look new.
#include "common/hash.h"

#include <cstdint>
#include <random>
#include <string>
#include <vector>

#include <gtest/gtest.h>

namespace metaadapt {
namespace {

constexpr uint64_t kPrime32 = 2654435761U;
constexpr uint64_t kPrime64 = 11400714785074694797ULL;

// The buffer of xxHash's own sanity check (cli/xsum_sanity_check.c): byte i
// is the top byte of kPrime32 * kPrime64^i.
std::string SanityBuffer(size_t size) {
  std::string buffer(size, '\0');
  uint64_t generator = kPrime32;
  for (size_t i = 0; i < size; ++i) {
    buffer[i] = static_cast<char>(generator >> 56);
    generator *= kPrime64;
  }
  return buffer;
}

// XXH64 from its specification (xxhash_spec.md), one byte at a time: words
// are assembled from bytes, lanes are indexed, nothing is read unaligned.
// Independent of the implementation under test on purpose.
uint64_t ReferenceXxh64(const std::string& input, uint64_t seed) {
  constexpr uint64_t p1 = 0x9E3779B185EBCA87ULL, p2 = 0xC2B2AE3D27D4EB4FULL,
                     p3 = 0x165667B19E3779F9ULL, p4 = 0x85EBCA77C2B2AE63ULL,
                     p5 = 0x27D4EB2F165667C5ULL;
  auto rotl = [](uint64_t x, int r) { return (x << r) | (x >> (64 - r)); };
  auto byte = [&](size_t i) { return uint64_t{static_cast<unsigned char>(input[i])}; };
  auto word = [&](size_t at, int bytes) {
    uint64_t value = 0;
    for (int k = bytes - 1; k >= 0; --k) value = (value << 8) | byte(at + k);
    return value;
  };
  auto round = [&](uint64_t acc, uint64_t lane) { return rotl(acc + lane * p2, 31) * p1; };
  const size_t n = input.size();
  size_t i = 0;
  uint64_t acc;
  if (n >= 32) {
    uint64_t lanes[4] = {seed + p1 + p2, seed + p2, seed, seed - p1};
    for (; i + 32 <= n; i += 32) {
      for (int lane = 0; lane < 4; ++lane) lanes[lane] = round(lanes[lane], word(i + 8 * lane, 8));
    }
    acc = rotl(lanes[0], 1) + rotl(lanes[1], 7) + rotl(lanes[2], 12) + rotl(lanes[3], 18);
    for (uint64_t lane : lanes) acc = (acc ^ round(0, lane)) * p1 + p4;
  } else {
    acc = seed + p5;
  }
  acc += n;
  for (; i + 8 <= n; i += 8) acc = rotl(acc ^ round(0, word(i, 8)), 27) * p1 + p4;
  for (; i + 4 <= n; i += 4) acc = rotl(acc ^ (word(i, 4) * p1), 23) * p2 + p3;
  for (; i < n; ++i) acc = rotl(acc ^ (byte(i) * p5), 11) * p1;
  acc ^= acc >> 33;
  acc *= p2;
  acc ^= acc >> 29;
  acc *= p3;
  acc ^= acc >> 32;
  return acc;
}

std::string RandomBytes(std::mt19937_64& rng, size_t size) {
  std::string bytes(size, '\0');
  for (char& c : bytes) c = static_cast<char>(rng() & 0xff);
  return bytes;
}

TEST(HashTest, MatchesPublishedXxh64Vectors) {
  EXPECT_EQ(Hash64("", 0), 0xEF46DB3751D8E999ULL);
  EXPECT_EQ(Hash64("a"), 0xD24EC4F1A98C6E5BULL);
  EXPECT_EQ(Hash64("abc"), 0x44BC2CF5AD770999ULL);
  EXPECT_EQ(Hash64("message digest"), 0x066ED728FCEEB3BEULL);
}

TEST(HashTest, MatchesXxhashSanityCheckVectorsWithAndWithoutSeed) {
  const std::string buffer = SanityBuffer(222);
  struct Case {
    size_t size;
    uint64_t seed;
    uint64_t expected;
  };
  const Case cases[] = {
      {0, 0, 0xEF46DB3751D8E999ULL},   {0, kPrime32, 0xAC75FDA2929B17EFULL},
      {1, 0, 0xE934A84ADB052768ULL},   {1, kPrime32, 0x5014607643A9B4C3ULL},
      {4, 0, 0x9136A0DCA57457EEULL},   {14, 0, 0x8282DCC4994E35C8ULL},
      {14, kPrime32, 0xC3BD6BF63DEB6DF0ULL}, {222, 0, 0xB641AE8CB691C174ULL},
      {222, kPrime32, 0x20CB8AB7AE10C14AULL},
  };
  for (const Case& c : cases) {
    EXPECT_EQ(Hash64(buffer.data(), c.size, c.seed), c.expected)
        << "size " << c.size << " seed " << c.seed;
  }
}

TEST(HashTest, AgreesWithAByteAtATimeReferenceOnRandomInputs) {
  std::mt19937_64 rng(20240601);
  for (size_t size = 0; size <= 100; ++size) {
    for (int trial = 0; trial < 8; ++trial) {
      const std::string input = RandomBytes(rng, size);
      const uint64_t seed = trial == 0 ? 0 : rng();
      ASSERT_EQ(Hash64(input, seed), ReferenceXxh64(input, seed))
          << "size " << size << " seed " << seed;
    }
  }
  for (size_t size : {255u, 256u, 1000u, 4097u, 1u << 20}) {
    const std::string input = RandomBytes(rng, size);
    EXPECT_EQ(Hash64(input), ReferenceXxh64(input, 0)) << "size " << size;
  }
}

TEST(HashTest, ReferenceAgreesWithSanityVectors) {
  // Guards the reference itself, so the comparison above means something.
  const std::string buffer = SanityBuffer(222);
  EXPECT_EQ(ReferenceXxh64(buffer.substr(0, 14), 0), 0x8282DCC4994E35C8ULL);
  EXPECT_EQ(ReferenceXxh64(buffer, kPrime32), 0x20CB8AB7AE10C14AULL);
}

TEST(HashTest, DoesNotDependOnTheAlignmentOfTheInput) {
  std::mt19937_64 rng(7);
  const std::string input = RandomBytes(rng, 200);
  std::vector<char> storage(input.size() + 16);
  for (size_t offset = 0; offset < 8; ++offset) {
    std::copy(input.begin(), input.end(), storage.begin() + offset);
    EXPECT_EQ(Hash64(storage.data() + offset, input.size()), Hash64(input)) << "offset " << offset;
  }
}

TEST(HashTest, SeedChangesTheHash) {
  EXPECT_NE(Hash64("step", 0), Hash64("step", 1));
}

TEST(HashBuilderTest, FieldBoundariesChangeTheHash) {
  EXPECT_NE(HashBuilder().Add("ab").Add("c").Finish(), HashBuilder().Add("a").Add("bc").Finish());
  EXPECT_NE(HashBuilder().Add("").Add("x").Finish(), HashBuilder().Add("x").Add("").Finish());
  EXPECT_NE(HashBuilder().Add("abc").Finish(), HashBuilder().Add("abc").Add("").Finish());
  EXPECT_NE(HashBuilder().Add(int64_t{1}).Add(int64_t{2}).Finish(),
            HashBuilder().Add(int64_t{2}).Add(int64_t{1}).Finish());
}

TEST(HashBuilderTest, AnIntegerDiffersFromItsBytesAsAString) {
  const int64_t value = 0x0102030405060708;
  const std::string bytes(reinterpret_cast<const char*>(&value), sizeof(value));
  EXPECT_NE(HashBuilder().Add(value).Finish(), HashBuilder().Add(bytes).Finish());
}

TEST(HashBuilderTest, SameFieldsGiveTheSameHash) {
  auto build = [] { return HashBuilder().Add(int64_t{42}).Add("frame").Add(int64_t{-1}).Finish(); };
  EXPECT_EQ(build(), build());
  EXPECT_NE(HashBuilder().Finish(), HashBuilder().Add("").Finish());
}

TEST(HashBuilderTest, IsChainedXxh64OfLengthFramedFields) {
  // The documented construction, recomputed with the reference: the builder's
  // output is persisted, so its definition must not drift.
  constexpr uint64_t p3 = 0x165667B19E3779F9ULL;
  uint64_t state = 0x6d657461616461ULL;
  const std::string field = "observation bytes";
  state = ReferenceXxh64(field, state ^ (field.size() * p3));
  const int64_t number = -7;
  state = ReferenceXxh64(std::string(reinterpret_cast<const char*>(&number), 8), state);
  EXPECT_EQ(HashBuilder().Add(field).Add(number).Finish(), state);
}

}  // namespace
}  // namespace metaadapt
